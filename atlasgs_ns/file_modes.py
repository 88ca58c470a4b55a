"""Atomic writes, and permissions for files and folders made with `tempfile` and then moved into place.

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


def replace_atomically(path: Path, data: bytes, overwrite: bool = True) -> Path:
    """Writes `data` to a temporary file next to `path` (plain-open() mode) and renames it onto `path`, so a
    reader never sees a partial file and an interrupted write leaves the old one. `overwrite` False: refuses
    (FileExistsError) to replace an existing file."""
    import tempfile

    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path}: exists; pass --overwrite to replace it")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        use_umask(Path(tmp))
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path
