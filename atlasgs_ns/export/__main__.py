"""`python -m atlasgs_ns.export ...`: the same exporter as `ns-export atlasgs-mesh`, without going through
nerfstudio's `ns-export` (for environments where the package's entry points are not visible to nerfstudio)."""

import tyro

from atlasgs_ns.export.mesh_export import ExportAtlasGSMesh


def entrypoint() -> None:
    # boolean options take a value (`--semantic-mesh False`), as under ns-export
    tyro.cli(tyro.conf.FlagConversionOff[ExportAtlasGSMesh]).main()


if __name__ == "__main__":
    entrypoint()
