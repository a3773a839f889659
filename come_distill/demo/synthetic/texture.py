"""Procedural textures: one baked, tileable tile per pattern with its mip pyramid, and mip-mapped sampling."""

from __future__ import annotations

import numpy as np

PATTERNS = ("noise", "bricks", "tiles", "stripes")
TILE = 16  # texture units in one baked tile: every pattern repeats with this period
TEXELS = 32  # texels per texture unit at full resolution
_SIDE = TILE * TEXELS
_LEVELS = _SIDE.bit_length()  # mip levels, _SIDE down to 1 texel a side
_LEVEL_OFFSETS = np.cumsum([0] + [(_SIDE >> level) ** 2 for level in range(_LEVELS - 1)]).astype(np.int32)
_PER_PATTERN = int(sum((_SIDE >> level) ** 2 for level in range(_LEVELS)))


def _tile_noise(rng: np.random.Generator, octaves: int = 5) -> np.ndarray:
    """Tileable fractal value noise ``[_SIDE, _SIDE]`` in [0, 1], ``octaves`` doublings from 1 cycle per unit."""
    coords = (np.arange(_SIDE, dtype=np.float32) + 0.5) / TEXELS
    value = np.zeros((_SIDE, _SIDE), np.float32)
    for octave in range(octaves):
        cells = TILE << octave
        lattice = rng.random((cells, cells), dtype=np.float32)
        x = coords * (1 << octave)
        i0 = np.floor(x).astype(np.int64) % cells
        i1 = (i0 + 1) % cells
        f = x - np.floor(x)
        f = f * f * (3 - 2 * f)
        top = lattice[i0][:, i0] + (lattice[i0][:, i1] - lattice[i0][:, i0]) * f[None, :]
        bottom = lattice[i1][:, i0] + (lattice[i1][:, i1] - lattice[i1][:, i0]) * f[None, :]
        value += 0.7**octave * (top + (bottom - top) * f[:, None])  # rough: fine octaves keep weight
    return np.clip(0.5 + 0.2 * (value - value.mean()) / value.std(), 0.0, 1.0)


def bake_textures(rng: np.random.Generator) -> np.ndarray:
    """Mip pyramids of one tile of each pattern in ``PATTERNS``, flattened pattern by pattern, level by level."""
    noise = _tile_noise(rng)
    v, u = np.meshgrid(*((np.arange(_SIDE, dtype=np.float32) + 0.5) / TEXELS,) * 2, indexing="ij")
    row = np.floor(v)
    along = u / 2 + 0.5 * (row % 2)
    shade = rng.random((TILE, TILE // 2), dtype=np.float32)[
        row.astype(int), np.floor(along).astype(int) % (TILE // 2)
    ]
    mortar = (along - np.floor(along) < 0.06) | (v - row < 0.1)
    motifs = {
        "bricks": np.where(mortar, 0.05, 0.35 + 0.5 * shade),
        "tiles": 0.2 + 0.6 * ((np.floor(u) + np.floor(v)) % 2),
        "stripes": np.where(u - np.floor(u) < 0.5, 0.85, 0.15),
    }
    levels = []
    for name in PATTERNS:
        image = noise if name == "noise" else 0.7 * motifs[name] + 0.3 * noise
        for _ in range(_LEVELS):
            levels.append(image.ravel())
            image = image.reshape(len(image) // 2, 2, -1, 2).mean(axis=(1, 3)) if len(image) > 1 else image
    return np.concatenate(levels).astype(np.float32)


def sample(
    texture: np.ndarray,
    pattern: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    texels: np.ndarray,
    dither: np.ndarray | None = None,
) -> np.ndarray:
    """Mip-mapped value in [0, 1] of baked ``texture`` at (``u``, ``v``) for a footprint of ``texels`` per pixel.

    Trilinear, or with ``dither`` (per point, in [0, 1)) one bilinear sample of a level
    chosen by dithering between the two nearest, at half the cost.
    """
    lod = np.minimum(np.log2(np.maximum(texels, np.float32(1))), np.float32(_LEVELS - 1))
    base = pattern.astype(np.int32) * _PER_PATTERN

    def bilinear(level: np.ndarray) -> np.ndarray:
        """Bilinear sample of mip ``level`` (per point), wrapping around the tile."""
        side = _SIDE >> level
        scale = np.ldexp(np.float32(TEXELS), -level)
        x, y = u * scale - np.float32(0.5), v * scale - np.float32(0.5)
        x0, y0 = np.floor(x), np.floor(y)
        fx, fy = x - x0, y - y0
        mask = side - 1
        x0, y0 = x0.astype(np.int32) & mask, y0.astype(np.int32) & mask
        x1, y1 = (x0 + 1) & mask, ((y0 + 1) & mask) * side
        start = base + _LEVEL_OFFSETS[level]
        y0 = start + y0 * side
        y1 = start + y1
        a, b, c, d = texture[y0 + x0], texture[y0 + x1], texture[y1 + x0], texture[y1 + x1]
        top = a + (b - a) * fx
        return top + (c + (d - c) * fx - top) * fy

    if dither is not None:
        return bilinear(np.minimum(lod + dither, np.float32(_LEVELS - 1)).astype(np.int32))
    low = lod.astype(np.int32)
    near = bilinear(low)
    return near + (bilinear(np.minimum(low + 1, _LEVELS - 1)) - near) * (lod - low)
