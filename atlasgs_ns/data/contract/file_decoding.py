"""Reading image and array files: completeness checks (PNG IEND, JPEG EOI), decoding, sizes and .npy/.npz
headers without decoding."""

from __future__ import annotations

import os
import zipfile
import zlib
from pathlib import Path
from typing import Optional, Tuple

import cv2
import numpy as np

from atlasgs_ns.data.contract.errors import SceneDataError


def _read_bytes(path: Path) -> bytes:
    try:
        return Path(path).read_bytes()
    except OSError as err:
        raise SceneDataError(path, f"cannot read file ({err.strerror or err})") from None


def _fully_decodes_with_pil(data: bytes) -> bool:
    import io

    from PIL import Image

    try:
        with Image.open(io.BytesIO(data)) as image:
            image.load()
        return True
    except (OSError, SyntaxError, ValueError):
        return False


def _check_complete(path: Path, data: bytes) -> None:
    """PNG must end with its IEND chunk, JPEG with its end-of-image marker; otherwise it was cut short
    (cv2 decodes a cut JPEG without complaint). Files with trailing bytes after the end marker are
    accepted when PIL can decode them fully."""
    suffix = path.suffix.lower()
    if suffix == ".png":
        if not data.startswith(b"\x89PNG\r\n\x1a\n"):
            raise SceneDataError(path, "not a PNG file (bad signature)")
        if b"IEND" not in data[-16:] and not _fully_decodes_with_pil(data):
            raise SceneDataError(path, "truncated PNG file (no IEND chunk at the end)")
    elif suffix in (".jpg", ".jpeg"):
        if not data.startswith(b"\xff\xd8"):
            raise SceneDataError(path, "not a JPEG file (bad signature)")
        if b"\xff\xd9" not in data[-64:] and not _fully_decodes_with_pil(data):
            raise SceneDataError(path, "truncated JPEG file (no end-of-image marker)")


def _decode_image(path: Path, flags: int) -> np.ndarray:
    data = _read_bytes(path)
    _check_complete(path, data)
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags)
    if image is None:
        raise SceneDataError(path, "cannot be decoded as an image (corrupt file)")
    return image


def _check_complete_cheap(path: Path) -> None:
    """`_check_complete` from the first and last bytes; the whole file is read only when they look wrong."""
    suffix = path.suffix.lower()
    if suffix not in (".png", ".jpg", ".jpeg"):
        return
    try:
        with open(path, "rb") as f:
            head = f.read(8)
            f.seek(max(0, f.seek(0, os.SEEK_END) - 64))
            tail = f.read()
    except OSError as err:
        raise SceneDataError(path, f"cannot read file ({err.strerror or err})") from None
    signature, marker, window = ((b"\x89PNG\r\n\x1a\n", b"IEND", 16) if suffix == ".png" else (b"\xff\xd8", b"\xff\xd9", 64))
    if not head.startswith(signature) or marker not in tail[-window:]:
        _check_complete(path, _read_bytes(path))


def image_size(path: Path) -> Tuple[int, int]:
    """(H, W) of an image or PNG map from its header (no decoding); a file cut short is an error."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as image:
            width, height = image.size
    except (OSError, UnidentifiedImageError, SyntaxError) as err:
        _check_complete(Path(path), _read_bytes(path))  # names truncation when that is the cause
        raise SceneDataError(path, f"cannot be read as an image, corrupt or not an image ({err})") from None
    _check_complete_cheap(Path(path))
    return int(height), int(width)


def read_image(path: Path) -> np.ndarray:
    """uint8 RGB [H, W, 3] (grey images are expanded, alpha is dropped)."""
    image = _decode_image(Path(path), cv2.IMREAD_COLOR)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def _load_array(path: Path) -> np.ndarray:
    """The array of a .npy file, or the single array of a .npz file."""
    path = Path(path)
    try:
        if path.suffix.lower() == ".npy":
            return np.load(path, allow_pickle=False)
        with np.load(path, allow_pickle=False) as archive:
            keys = list(archive.files)
            if len(keys) != 1:
                raise SceneDataError(path, f"a .npz map must hold exactly one array, found {len(keys)}: {keys}")
            return archive[keys[0]]
    except SceneDataError:
        raise
    except (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error, KeyError) as err:
        raise SceneDataError(path, f"cannot be loaded, truncated or corrupt ({type(err).__name__}: {err})") from None


def _read_npy_header(f, path: Path, available: Optional[int]) -> Tuple[Tuple[int, ...], np.dtype]:
    """(shape, dtype) of the .npy stream `f` from its header; `available`: the stream's size in bytes, which
    must hold all the data the header announces (a file cut short is caught without reading it)."""
    version = np.lib.format.read_magic(f)
    readers = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}
    if version not in readers:
        array = _load_array(path)  # rare format 3.0: read it whole
        return tuple(array.shape), array.dtype
    shape, _, dtype = readers[version](f)
    if available is not None and not dtype.hasobject:
        needed = f.tell() + int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        if available < needed:
            raise SceneDataError(path, f"truncated or corrupt: its header announces a {tuple(shape)} {dtype} "
                                 f"array, {needed} bytes in all, but it has {available} bytes")
    return tuple(shape), dtype


def _peek_array_header(path: Path) -> Tuple[Tuple[int, ...], np.dtype]:
    """(shape, dtype) of a .npy/.npz array from its header only; a truncated file is an error."""
    path = Path(path)
    try:
        if path.suffix.lower() == ".npy":
            with open(path, "rb") as f:
                return _read_npy_header(f, path, path.stat().st_size)
        with zipfile.ZipFile(path) as archive:
            infos = [i for i in archive.infolist() if i.filename.endswith(".npy")]
            if len(infos) != 1:
                keys = [i.filename[:-4] for i in infos]
                raise SceneDataError(path, f"a .npz map must hold exactly one array, found {len(keys)}: {keys}")
            with archive.open(infos[0]) as f:
                return _read_npy_header(f, path, infos[0].file_size)
    except SceneDataError:
        raise
    except (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error, KeyError) as err:
        raise SceneDataError(path, f"cannot be loaded, truncated or corrupt ({type(err).__name__}: {err})") from None


def _peek_array_shape(path: Path) -> Tuple[int, ...]:
    """Shape of a .npy/.npz array from its header only."""
    return _peek_array_header(path)[0]


def peek_map_hw(path: Path) -> Tuple[int, int]:
    """(H, W) of a per-image map from its header (PNG or npy/npz), for cheap size checks."""
    path = Path(path)
    if path.suffix.lower() == ".png":
        return image_size(path)
    shape = _peek_array_shape(path)
    if len(shape) < 2:
        raise SceneDataError(path, f"expected an [H, W, ...] array, got shape {shape}")
    return int(shape[0]), int(shape[1])


