"""`python -m atlasgs_ns.export ...`: the same exporter as `ns-export atlasgs-mesh`, without the ns-export hook
(for environments where .pth files are not processed, e.g. packages installed with `pip --target`)."""

import tyro

from atlasgs_ns.export.mesh_export import ExportAtlasGSMesh


def entrypoint() -> None:
    tyro.cli(ExportAtlasGSMesh).main()


if __name__ == "__main__":
    entrypoint()
