"""Adds the `atlasgs-mesh` subcommand to nerfstudio's `ns-export`.

nerfstudio builds its exporter subcommands as a fixed Union (`nerfstudio.scripts.exporter.Commands`)
with no plugin hook. What every install mode (regular, editable, wheel) does have is nerfstudio's entry
point discovery: importing `nerfstudio.scripts.exporter` imports `nerfstudio.configs.method_configs`,
which imports our `nerfstudio.method_configs` entry points, hence `atlasgs_ns`, whose `__init__` calls
`install()` here. By then the exporter module is half-executed (its `Commands` is not defined yet), so
`install()` handles three states of that module:

- not imported yet: a meta-path finder patches it right after it has run (`import atlasgs_ns` first);
- being imported (the `ns-export` case above): the module's class is swapped for one that extends
  `Commands` at the first attribute access after `Commands` exists, which is `ns-export`'s own
  `from nerfstudio.scripts.exporter import entrypoint`; the class is then restored;
- already imported: `Commands` is extended in place.

Nothing here imports nerfstudio, tyro or torch until the exporter itself is imported. No file outside
our package is installed or changed, so `pip uninstall` and reinstalling nerfstudio need no clean-up.
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import sys
import types
from typing import Optional

TARGET = "nerfstudio.scripts.exporter"
SUBCOMMAND = "atlasgs-mesh"


def extend_commands(module: types.ModuleType) -> bool:
    """Appends our subcommand to `module.Commands`; returns False if the structure is not recognised."""
    import typing

    import tyro

    from atlasgs_ns.export.mesh_export import ExportAtlasGSMesh

    commands = module.__dict__.get("Commands")
    outer = typing.get_args(commands)  # FlagConversionOff[X] is Annotated[X, marker]
    if not outer or typing.get_origin(outer[0]) is not typing.Union:
        return False
    members = typing.get_args(outer[0])
    if any(typing.get_args(m) and typing.get_args(m)[0] is ExportAtlasGSMesh for m in members):
        return True
    ours = typing.Annotated[ExportAtlasGSMesh, tyro.conf.subcommand(name=SUBCOMMAND)]
    module.Commands = tyro.conf.FlagConversionOff[typing.Union[members + (ours,)]]  # type: ignore[valid-type]
    return True


def _extend_or_warn(module: types.ModuleType) -> None:
    try:
        if not extend_commands(module):
            print(f"[atlasgs_ns] warning: {module.__name__}.Commands has an unknown shape; "
                  f"'ns-export {SUBCOMMAND}' is unavailable", file=sys.stderr)
    except Exception as err:  # never break ns-export itself
        print(f"[atlasgs_ns] warning: could not add 'ns-export {SUBCOMMAND}': {err}", file=sys.stderr)


class _ExtendOnFirstUse(types.ModuleType):
    """Class of a half-imported exporter module: the first attribute access once `Commands` exists extends it."""

    def __getattribute__(self, name: str):
        namespace = types.ModuleType.__getattribute__(self, "__dict__")
        if "Commands" in namespace:
            self.__class__ = types.ModuleType
            _extend_or_warn(self)
        return types.ModuleType.__getattribute__(self, name)


class _PatchingLoader(importlib.abc.Loader):
    def __init__(self, inner: importlib.abc.Loader):
        self.inner = inner

    def create_module(self, spec):
        return self.inner.create_module(spec)

    def exec_module(self, module) -> None:
        self.inner.exec_module(module)  # type: ignore[attr-defined]
        _extend_or_warn(module)


class _ExporterFinder(importlib.abc.MetaPathFinder):
    def __init__(self, target: str):
        self.target = target
        self.searching = False

    def find_spec(self, fullname, path, target=None) -> Optional[importlib.machinery.ModuleSpec]:
        # `searching`: another finder that also asks every finder (e.g. an older install's hook) must not
        # send the search back here forever
        if fullname != self.target or self.searching:
            return None
        self.searching = True
        try:
            for finder in sys.meta_path:
                if finder is self or not hasattr(finder, "find_spec"):
                    continue
                spec = finder.find_spec(fullname, path, target)
                if spec is not None and spec.loader is not None:
                    spec.loader = _PatchingLoader(spec.loader)
                    return spec
            return None
        finally:
            self.searching = False


def install(target: str = TARGET) -> str:
    """Arranges for `target`'s Commands to gain our subcommand; returns which of the three cases applied."""
    module = sys.modules.get(target)
    if module is None:
        if not any(isinstance(f, _ExporterFinder) and f.target == target for f in sys.meta_path):
            sys.meta_path.insert(0, _ExporterFinder(target))
        return "on import"
    if "Commands" in module.__dict__:
        _extend_or_warn(module)
        return "in place"
    if type(module) is types.ModuleType:
        module.__class__ = _ExtendOnFirstUse
    return "after import"
