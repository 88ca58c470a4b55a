"""Adds the `atlasgs-mesh` subcommand to nerfstudio's `ns-export`.

nerfstudio builds its exporter subcommands as a fixed Union (`nerfstudio.scripts.exporter.Commands`)
with no plugin hook. Our wheel installs `atlasgs_ns_export.pth`, which imports this top-level module at
interpreter start-up; it only registers an import hook (no heavy imports, and it does not import
`atlasgs_ns`, so which copy of the package a process uses is still decided by its sys.path). When
`nerfstudio.scripts.exporter` is imported (by `ns-export` or anyone), the hook appends
`Annotated[ExportAtlasGSMesh, subcommand("atlasgs-mesh")]` to `Commands` right after the module ran.

Why this mechanism: it needs no change to nerfstudio's files, so reinstalling nerfstudio keeps it;
reinstalling us rewrites our own .pth; `pip uninstall atlasgs_ns` removes the .pth with the package
(it is in our RECORD), and a stale .pth without the package is a no-op (the import is guarded).
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import sys
from typing import Optional

TARGET = "nerfstudio.scripts.exporter"
SUBCOMMAND = "atlasgs-mesh"


def extend_commands(module) -> bool:
    """Appends our subcommand to `module.Commands`; returns False if the structure is not recognised."""
    import typing

    import tyro

    from atlasgs_ns.export.mesh_export import ExportAtlasGSMesh

    commands = getattr(module, "Commands", None)
    outer = typing.get_args(commands)  # FlagConversionOff[X] is Annotated[X, marker]
    if not outer or typing.get_origin(outer[0]) is not typing.Union:
        return False
    members = typing.get_args(outer[0])
    if any(typing.get_args(m) and typing.get_args(m)[0] is ExportAtlasGSMesh for m in members):
        return True
    ours = typing.Annotated[ExportAtlasGSMesh, tyro.conf.subcommand(name=SUBCOMMAND)]
    module.Commands = tyro.conf.FlagConversionOff[typing.Union[members + (ours,)]]  # type: ignore[valid-type]
    return True


class _PatchingLoader(importlib.abc.Loader):
    def __init__(self, inner: importlib.abc.Loader):
        self.inner = inner

    def create_module(self, spec):
        return self.inner.create_module(spec)

    def exec_module(self, module) -> None:
        self.inner.exec_module(module)  # type: ignore[attr-defined]
        try:
            if not extend_commands(module):
                print(f"[atlasgs_ns] warning: {TARGET}.Commands has an unknown shape; "
                      f"'ns-export {SUBCOMMAND}' is unavailable", file=sys.stderr)
        except Exception as err:  # never break ns-export itself
            print(f"[atlasgs_ns] warning: could not add 'ns-export {SUBCOMMAND}': {err}", file=sys.stderr)


class _ExporterFinder(importlib.abc.MetaPathFinder):
    def find_spec(self, fullname, path, target=None) -> Optional[importlib.machinery.ModuleSpec]:
        if fullname != TARGET:
            return None
        for finder in sys.meta_path:
            if finder is self or not hasattr(finder, "find_spec"):
                continue
            spec = finder.find_spec(fullname, path, target)
            if spec is not None and spec.loader is not None:
                spec.loader = _PatchingLoader(spec.loader)
                return spec
        return None


def install() -> None:
    if any(isinstance(f, _ExporterFinder) for f in sys.meta_path):
        return
    if TARGET in sys.modules:  # imported before us: patch in place
        extend_commands(sys.modules[TARGET])
        return
    sys.meta_path.insert(0, _ExporterFinder())


install()
