"""atlasgs_ns: AtlasGS (Atlanta-world guided implicit-structured 2D Gaussians) for nerfstudio."""

from atlasgs_ns.engine.checkpoint_compat import allow_numpy_scalars_in_checkpoints as _allow
from atlasgs_ns.export.ns_export_hook import install as _install_ns_export_subcommand

_allow()
_install_ns_export_subcommand()  # `ns-export atlasgs-mesh` (see atlasgs_ns/export/ns_export_hook.py)
