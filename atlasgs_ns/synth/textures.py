"""Procedural, view-consistent albedo: every texture is a function of the hit point's 2D
coordinates on its plane (metres), so all views see the same surface pattern."""

from __future__ import annotations

import numpy as np

from .layout import Surface

_M1, _M2 = np.uint64(0xFF51AFD7ED558CCD), np.uint64(0xC4CEB9FE1A85EC53)


def hash2(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """Deterministic hash of integer lattice points -> [N] floats in [0, 1)."""
    with np.errstate(over="ignore"):
        h = ix.astype(np.int64).view(np.uint64) * np.uint64(0x9E3779B97F4A7C15)
        h ^= iy.astype(np.int64).view(np.uint64) * np.uint64(0xC2B2AE3D27D4EB4F)
        h ^= np.uint64((seed * 0x165667B1) & 0xFFFFFFFFFFFFFFFF)
        for mult in (_M1, _M2):
            h ^= h >> np.uint64(33)
            h *= mult
        h ^= h >> np.uint64(33)
    return (h >> np.uint64(11)).astype(np.float64) / float(1 << 53)


def value_noise(u: np.ndarray, v: np.ndarray, seed: int) -> np.ndarray:
    """Smooth 2D value noise in [0, 1] at unit lattice spacing. u, v: [N]."""
    iu, iv = np.floor(u), np.floor(v)
    fu, fv = u - iu, v - iv
    su, sv = fu * fu * (3 - 2 * fu), fv * fv * (3 - 2 * fv)
    iu, iv = iu.astype(np.int64), iv.astype(np.int64)
    n00, n10 = hash2(iu, iv, seed), hash2(iu + 1, iv, seed)
    n01, n11 = hash2(iu, iv + 1, seed), hash2(iu + 1, iv + 1, seed)
    return (n00 * (1 - su) + n10 * su) * (1 - sv) + (n01 * (1 - su) + n11 * su) * sv


def fbm(u: np.ndarray, v: np.ndarray, freq: float, octaves: int, seed: int, gain: float = 0.5) -> np.ndarray:
    """Fractal value noise [N], roughly in [0, 1], base frequency `freq` cycles per metre."""
    total, norm, amp = np.zeros_like(u), 0.0, 1.0
    for k in range(octaves):
        f = freq * 2.0**k
        total += amp * value_noise(u * f + 17.3 * k, v * f - 5.1 * k, seed + 7919 * k)
        norm += amp
        amp *= gain
    return total / norm


def _modulate(color: np.ndarray, factor: np.ndarray) -> np.ndarray:
    return np.clip(color[None, :] * factor[:, None], 0.0, 1.0)


def _plain(uv: np.ndarray, s: Surface, contrast: float) -> np.ndarray:
    """Low-texture paint: base colour with subtle low-contrast blotches and grain."""
    blotch = fbm(uv[:, 0], uv[:, 1], 1.5, 3, s.seed) - 0.5
    grain = fbm(uv[:, 0], uv[:, 1], 12.0, 2, s.seed + 1) - 0.5
    return _modulate(s.color, 1.0 + contrast * (2.0 * blotch + 0.8 * grain))


def _tiles(uv: np.ndarray, s: Surface, tile: float, grout: float, contrast: float) -> np.ndarray:
    iu, iv = np.floor(uv[:, 0] / tile), np.floor(uv[:, 1] / tile)
    fu, fv = uv[:, 0] / tile - iu, uv[:, 1] / tile - iv
    tone = 1.0 + 0.35 * (hash2(iu.astype(np.int64), iv.astype(np.int64), s.seed) - 0.5)
    marble = fbm(uv[:, 0], uv[:, 1], 3.0, 4, s.seed + 3) - 0.5
    factor = tone * (1.0 + 2.0 * contrast * marble)
    g = grout / tile
    in_grout = (fu < g) | (fu > 1 - g) | (fv < g) | (fv > 1 - g)
    factor = np.where(in_grout, 0.45, factor)
    return _modulate(s.color, factor)


def _wood(uv: np.ndarray, s: Surface) -> np.ndarray:
    width, length = 0.18, 1.2
    row = np.floor(uv[:, 1] / width)
    shift = hash2(row.astype(np.int64), np.zeros_like(row, dtype=np.int64), s.seed) * length
    col = np.floor((uv[:, 0] + shift) / length)
    fu, fv = (uv[:, 0] + shift) / length - col, uv[:, 1] / width - row
    tone = 1.0 + 0.4 * (hash2(row.astype(np.int64), col.astype(np.int64), s.seed + 1) - 0.5)
    grain = fbm(uv[:, 0] * 0.15, uv[:, 1] * 4.0, 10.0, 3, s.seed + 2) - 0.5
    knots = fbm(uv[:, 0], uv[:, 1], 6.0, 2, s.seed + 4)
    factor = tone * (1.0 + 0.6 * grain) * np.where(knots > 0.72, 0.6, 1.0)
    seam = (fv < 0.04) | (fv > 0.96) | (fu < 0.006) | (fu > 0.994)
    return _modulate(s.color, np.where(seam, 0.4, factor))


def _object(uv: np.ndarray, s: Surface) -> np.ndarray:
    """High-contrast camouflage of three colours plus dots: many stable SIFT features."""
    palette = np.stack([s.color, 1.0 - s.color, np.roll(s.color, 1) * 0.5 + 0.1])
    a = fbm(uv[:, 0], uv[:, 1], 4.0, 3, s.seed)
    b = fbm(uv[:, 0], uv[:, 1], 9.0, 2, s.seed + 5)
    idx = np.where(a > 0.55, 1, np.where(b > 0.6, 2, 0))
    rgb = palette[idx] * (0.85 + 0.3 * fbm(uv[:, 0], uv[:, 1], 25.0, 1, s.seed + 6))[:, None]
    return np.clip(rgb, 0.0, 1.0)


def _facade(uv: np.ndarray, s: Surface) -> np.ndarray:
    """Building wall: plaster with windows on a 2 m x 3 m grid, each window a different shade."""
    base = _plain(uv, s, 0.06)
    cu, cv = np.floor(uv[:, 0] / 2.0), np.floor(uv[:, 1] / 3.0)
    fu, fv = uv[:, 0] / 2.0 - cu, uv[:, 1] / 3.0 - cv
    window = (fu > 0.2) & (fu < 0.8) & (fv > 0.3) & (fv < 0.8) & (uv[:, 1] > 0.5)
    frame = (fu > 0.16) & (fu < 0.84) & (fv > 0.26) & (fv < 0.84) & ~window & (uv[:, 1] > 0.5)
    shade = 0.15 + 0.4 * hash2(cu.astype(np.int64), cv.astype(np.int64), s.seed + 9)
    glass = np.stack([shade * 0.8, shade * 0.9, shade * 1.1], 1)
    out = np.where(window[:, None], glass, base)
    return np.where(frame[:, None], 0.92, out)


def albedo(uv: np.ndarray, surface: Surface) -> np.ndarray:
    """[N, 2] plane coordinates of hits on `surface` -> [N, 3] albedo in [0, 1]."""
    t = surface.texture
    if t == "wall":
        return _plain(uv, surface, 0.09)
    if t == "ceiling":
        return _plain(uv, surface, 0.12)
    if t == "floor_tiles":
        return _tiles(uv, surface, tile=0.6, grout=0.012, contrast=0.25)
    if t == "floor_wood":
        return _wood(uv, surface)
    if t == "ground":
        return _tiles(uv, surface, tile=1.0, grout=0.02, contrast=0.45)
    if t == "object":
        return _object(uv, surface)
    if t == "facade":
        return _facade(uv, surface)
    if t == "roof":
        return _plain(uv, surface, 0.15)
    raise ValueError(f"unknown texture kind {t!r}")
