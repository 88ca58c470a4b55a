"""The single line of `atlasgs_ns_export.pth` (setup.py writes it; tests check it).

A stale .pth left without the package must not break Python start-up, so the import is guarded.
"""

PTH_NAME = "atlasgs_ns_export.pth"
PTH_LINE = "import sys; exec('try:\\n import atlasgs_ns_export_hook\\nexcept Exception:\\n pass')\n"
