"""atlasgs_ns: AtlasGS (Atlanta-world guided implicit-structured 2D Gaussians) for nerfstudio."""

from atlasgs_ns.checkpoint_compat import allow_numpy_scalars_in_checkpoints as _allow

_allow()
