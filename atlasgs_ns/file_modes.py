"""Permissions for files and folders made with `tempfile` and then moved into place.

`tempfile.mkstemp` and `mkdtemp` create 0600 files and 0700 folders whatever the umask, so an output
written through them and renamed would be private to its owner. Every output gets the mode a plain
`open()` or `mkdir()` would have given it instead: 0666 or 0777 minus the user's umask.
"""

from __future__ import annotations

import os
from pathlib import Path


def current_umask() -> int:
    mask = os.umask(0)  # the only portable way to read it is to set it; put it straight back
    os.umask(mask)
    return mask


def use_umask(path: Path, directory: bool = False) -> None:
    """Sets `path`'s mode to what creating it normally would have: (0777 or 0666) & ~umask."""
    os.chmod(path, (0o777 if directory else 0o666) & ~current_umask())
