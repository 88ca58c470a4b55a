"""Atomic writes of the structured outputs that refuse to replace a file unless asked to."""

from __future__ import annotations

import json
from pathlib import Path

from atlasgs_ns.file_modes import replace_atomically


def write_bytes_atomic(path: Path, data: bytes, overwrite: bool = False) -> Path:
    """Writes `data` to `path` through a temporary file; refuses to replace a file unless `overwrite`."""
    return replace_atomically(path, data, overwrite)


def write_json(path: Path, data: dict, overwrite: bool = False) -> Path:
    return write_bytes_atomic(path, (json.dumps(data, indent=2) + "\n").encode("utf-8"), overwrite)
