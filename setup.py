"""Only here to ship `atlasgs_ns_export.pth` at the root of site-packages (see atlasgs_ns_export_hook.py).

Everything else about the package lives in pyproject.toml.
"""

import runpy
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

_pth = runpy.run_path(str(Path(__file__).parent / "atlasgs_ns" / "_pth_line.py"))
PTH_NAME, PTH_LINE = _pth["PTH_NAME"], _pth["PTH_LINE"]


class build_py_with_pth(build_py):
    def run(self):
        super().run()
        target = Path(self.build_lib) / PTH_NAME
        target.write_text(PTH_LINE)

    def get_outputs(self, include_bytecode=1):
        return super().get_outputs(include_bytecode) + [str(Path(self.build_lib) / PTH_NAME)]


setup(cmdclass={"build_py": build_py_with_pth})
