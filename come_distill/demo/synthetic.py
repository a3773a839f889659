"""Small TartanAir-v1-layout datasets of procedural scenes, ray cast in numpy, for tests and the quick start.

Conventions follow TartanAir: the world and the camera body are NED (x forward,
y right, z down); the ground is the plane z = 0; ``pose_left.txt`` has one line
``tx ty tz qx qy qz qw`` per frame (camera position and orientation in the world);
depth is z-depth in metres, ``SKY_DEPTH`` where a ray hits nothing; the focal length
is width / 2 (90 degree horizontal field of view, TartanAir's 320 px at 640x480).

A scene is one env: textured ground, textured boxes (buildings, crates, walls),
thin structures (poles, rails, beams) and a smooth, untextured, bright sky; its
kind (street, field, yard), lighting and materials are drawn from the seed and the
env name. Cameras move forward along a free corridor ``|y| < 3.5 m`` with smooth
sinusoidal sway, yaw, pitch and roll; ``Hard`` trajectories move faster and turn more.
Everything is a pure function of the seed, so two runs write the same bytes.
"""

from __future__ import annotations

import os
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

ENV_NAMES: tuple[str, ...] = (
    "abandonedfactory",
    "neighborhood",
    "seasidetown",
    "amusement",
    "carwelding",
    "endofworld",
    "gascola",
    "hospital",
    "japanesealley",
    "ocean",
    "office",
    "oldtown",
    "seasonsforest",
    "soulcity",
    "westerndesert",
)
SCENE_KINDS: tuple[str, ...] = ("street", "field", "yard")
DIFFICULTIES: tuple[str, ...] = ("Easy", "Hard")
SKY_DEPTH = 1000.0

_LANE = 3.5  # half-width (m) of the corridor kept free for the cameras
_MAX_SPEED = 0.7  # m per frame, the fastest (Hard) trajectories
_LIGHTS = {  # sun elevation range (deg), sun colour, ambient, sky horizon, sky zenith, fog distance range (m)
    "noon": ((55, 75), (0.75, 0.72, 0.66), (0.38, 0.4, 0.45), (0.86, 0.9, 0.95), (0.42, 0.62, 0.93), (150, 300)),
    "evening": ((8, 20), (0.9, 0.66, 0.42), (0.42, 0.39, 0.48), (1.0, 0.8, 0.6), (0.5, 0.58, 0.85), (90, 180)),
    "overcast": ((40, 70), (0.25, 0.25, 0.25), (0.62, 0.62, 0.64), (0.86, 0.87, 0.89), (0.74, 0.76, 0.8), (60, 120)),
}
_PATTERNS = ("noise", "bricks", "tiles", "stripes")
_TILE = 16  # texture units in one baked tile: every pattern repeats with this period
_TEXELS = 32  # texels per texture unit at full resolution
_SIDE = _TILE * _TEXELS
_LEVELS = _SIDE.bit_length()  # mip levels, _SIDE down to 1 texel a side
_LEVEL_OFFSETS = np.cumsum([0] + [(_SIDE >> level) ** 2 for level in range(_LEVELS - 1)]).astype(np.int32)
_DETAIL = 8  # frequency of the fine-grain noise layer, relative to an object's texture
_BAYER = (np.array([[0, 8, 2, 10], [12, 4, 14, 6], [3, 11, 1, 9], [15, 7, 13, 5]], np.float32) + 0.5) / 16
_PER_PATTERN = int(sum((_SIDE >> level) ** 2 for level in range(_LEVELS)))


@dataclass(frozen=True, eq=False)
class Scene:
    """Geometry, materials and light of one env; object 0 is the ground, then boxes, then poles."""

    kind: str
    box_lo: np.ndarray  # [K, 3] min corner (NED, m)
    box_hi: np.ndarray  # [K, 3] max corner
    poles: np.ndarray  # [P, 4] centre x, centre y, radius, height (vertical cylinders standing on z = 0)
    color_a: np.ndarray  # [1+K+P, 3] light albedo of each object's texture
    color_b: np.ndarray  # [1+K+P, 3] dark albedo
    scale: np.ndarray  # [1+K+P] texture units per metre
    pattern: np.ndarray  # [1+K+P] index into _PATTERNS
    offset: np.ndarray  # [1+K+P, 2] texture offset (units), so objects show different parts of the tile
    sun: np.ndarray  # [3] unit vector towards the sun
    sun_color: np.ndarray  # [3]
    ambient: np.ndarray  # [3]
    horizon: np.ndarray  # [3] sky (and haze) colour at the horizon
    zenith: np.ndarray  # [3] sky colour straight up
    fog: float  # haze distance (m): at that distance 63% of a surface's colour is haze
    texture: np.ndarray  # float32 mip pyramids of the patterns, see _bake_textures


def _rng(seed: int, *names: str | int) -> np.random.Generator:
    """A generator fixed by the seed and names (env, difficulty, trajectory), stable across runs."""
    return np.random.default_rng([seed, *(zlib.crc32(n.encode()) if isinstance(n, str) else n for n in names)])


def _add_box(boxes: list[tuple[float, ...]], x0: float, x1: float, y0: float, y1: float, z0: float, z1: float) -> None:
    """Append an axis-aligned box given by its ranges along x, y and z."""
    boxes.append((min(x0, x1), min(y0, y1), min(z0, z1), max(x0, x1), max(y0, y1), max(z0, z1)))


def _street(rng: np.random.Generator, x0: float, x1: float) -> tuple[list, list]:
    """Rows of buildings on both sides of the corridor, lamp posts along the kerbs."""
    boxes: list[tuple[float, ...]] = []
    poles: list[tuple[float, ...]] = []
    for side in (-1.0, 1.0):
        x = x0 - 40.0
        while x < x1 + 60.0:
            length = rng.uniform(5.0, 14.0)
            inner = _LANE + rng.uniform(1.0, 3.0)
            _add_box(
                boxes,
                x,
                x + length,
                side * inner,
                side * (inner + rng.uniform(4.0, 10.0)),
                -rng.uniform(4.0, 16.0),
                0.0,
            )
            x += length + rng.choice([0.0, rng.uniform(1.0, 4.0)])
        x = x0 - 40.0 + rng.uniform(0.0, 6.0)
        while x < x1 + 60.0:
            poles.append((x, side * (_LANE + 0.5), rng.uniform(0.06, 0.12), rng.uniform(3.5, 6.0)))
            x += rng.uniform(7.0, 12.0)
    return boxes, poles


def _field(rng: np.random.Generator, x0: float, x1: float) -> tuple[list, list]:
    """Open ground with scattered crates, a fence of posts and rails, tree trunks and far blocks."""
    boxes: list[tuple[float, ...]] = []
    poles: list[tuple[float, ...]] = []
    for _ in range(int(rng.integers(10, 16) + (x1 - x0) / 4)):
        x, y = rng.uniform(x0 - 30.0, x1 + 50.0), rng.choice([-1.0, 1.0]) * rng.uniform(_LANE + 1.5, _LANE + 25.0)
        w, d, h = rng.uniform(0.5, 4.0, size=3) * (1.0, 1.0, 1.3)
        _add_box(boxes, x - w / 2, x + w / 2, y - d / 2, y + d / 2, -h, 0.0)
    for _ in range(3):  # blocks across the corridor, beyond where the cameras go
        x = x1 + rng.uniform(12.0, 30.0)
        y = rng.uniform(-_LANE, _LANE)
        _add_box(
            boxes,
            x,
            x + rng.uniform(1.0, 3.0),
            y - rng.uniform(1.0, 3.0),
            y + rng.uniform(1.0, 3.0),
            -rng.uniform(1.0, 4.0),
            0.0,
        )
    for _ in range(4):  # far buildings or hills on the horizon
        x, y = rng.uniform(x0 + 40.0, x1 + 120.0), rng.uniform(-80.0, 80.0)
        if abs(y) > _LANE + 10.0:
            _add_box(
                boxes, x, x + rng.uniform(10.0, 30.0), y, y + rng.uniform(10.0, 30.0), -rng.uniform(6.0, 20.0), 0.0
            )
    side = rng.choice([-1.0, 1.0])
    y_fence = side * (_LANE + 0.3)
    x = x0 - 20.0
    while x < x1 + 40.0:
        poles.append((x, y_fence, 0.05, 1.2))
        x += 2.5
    for height in (0.5, 1.0):
        _add_box(boxes, x0 - 20.0, x, y_fence - 0.02, y_fence + 0.02, -height - 0.04, -height)
    for _ in range(int(rng.integers(6, 12))):
        poles.append(
            (
                rng.uniform(x0 - 20.0, x1 + 40.0),
                -side * rng.uniform(_LANE + 1.0, _LANE + 15.0),
                rng.uniform(0.12, 0.3),
                rng.uniform(3.0, 8.0),
            )
        )
    return boxes, poles


def _yard(rng: np.random.Generator, x0: float, x1: float) -> tuple[list, list]:
    """A walled yard: long walls, stacked containers, pipes and thin beams across the sky."""
    boxes: list[tuple[float, ...]] = []
    poles: list[tuple[float, ...]] = []
    half = _LANE + rng.uniform(6.0, 10.0)
    start, end = x0 - rng.uniform(15.0, 25.0), x1 + rng.uniform(25.0, 40.0)
    wall = rng.uniform(5.0, 10.0)
    for side in (-1.0, 1.0):
        _add_box(boxes, start, end, side * half, side * (half + 0.5), -wall, 0.0)
    _add_box(boxes, end, end + 0.5, -half, half, -wall, 0.0)
    _add_box(boxes, start - 0.5, start, -half, half, -wall, 0.0)
    for side in (-1.0, 1.0):
        x = start + rng.uniform(0.0, 3.0)
        while x < end - 3.0:
            length, depth, height = rng.uniform(2.0, 6.0), rng.uniform(2.0, 3.0), rng.uniform(2.0, 3.0)
            y = side * (_LANE + rng.uniform(1.0, half - _LANE - depth - 0.5))
            for level in range(int(rng.integers(1, 3))):
                _add_box(boxes, x, x + length, y, y + side * depth, -height * (level + 1), -height * level)
            x += length + rng.uniform(0.5, 4.0)
    for _ in range(int(rng.integers(8, 16))):
        x, y = rng.uniform(start, end), rng.choice([-1.0, 1.0]) * rng.uniform(_LANE + 0.4, half - 0.3)
        poles.append((x, y, rng.uniform(0.08, 0.25), rng.uniform(3.0, wall + 2.0)))
    x = start + rng.uniform(2.0, 8.0)
    while x < end:
        z = -rng.uniform(4.5, wall)
        _add_box(boxes, x, x + rng.uniform(0.1, 0.3), -half, half, z - rng.uniform(0.1, 0.3), z)
        x += rng.uniform(5.0, 12.0)
    return boxes, poles


_BUILDERS = {"street": _street, "field": _field, "yard": _yard}


def make_scene(env: str, seed: int = 0, extent: float = 20.0) -> Scene:
    """The scene of ``env`` for ``seed``, with room for cameras moving from x = 0 to x = ``extent``."""
    rng = _rng(seed, env)
    kind = SCENE_KINDS[int(rng.integers(len(SCENE_KINDS)))]
    light = list(_LIGHTS)[int(rng.integers(len(_LIGHTS)))]
    elevation_range, sun_color, ambient, horizon, zenith, fog_range = _LIGHTS[light]
    boxes, poles = _BUILDERS[kind](rng, 0.0, extent)
    box = np.asarray(boxes, dtype=np.float32).reshape(-1, 6)
    pole = np.asarray(poles, dtype=np.float32).reshape(-1, 4)
    n = 1 + len(box) + len(pole)
    tone = rng.uniform(0.35, 0.85, size=(n, 1)) * rng.uniform(0.75, 1.0, size=(n, 3))
    pattern = rng.integers(len(_PATTERNS), size=n)
    pattern[0] = rng.choice([0, 2])  # ground: plain noise or paving
    scale = rng.uniform(0.5, 2.0, size=n)
    scale[0] = rng.uniform(1.5, 3.0)  # ground: finer detail, it is seen close up
    tone[0] *= rng.uniform(0.55, 0.85) / tone[0].max()  # ground: not too dark
    elevation, azimuth = np.radians(rng.uniform(*elevation_range)), rng.uniform(0.0, 2 * np.pi)
    sun = np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), -np.sin(elevation)])
    tint = rng.uniform(0.97, 1.03, size=3)
    return Scene(
        kind=kind,
        box_lo=box[:, :3],
        box_hi=box[:, 3:],
        poles=pole,
        color_a=tone.astype(np.float32),
        color_b=(tone * rng.uniform(0.25, 0.6, size=(n, 1))).astype(np.float32),
        scale=scale.astype(np.float32),
        pattern=pattern,
        offset=rng.uniform(0.0, _TILE, size=(n, 2)).astype(np.float32),
        sun=sun.astype(np.float32),
        sun_color=np.asarray(sun_color, np.float32) * tint.astype(np.float32),
        ambient=np.asarray(ambient, np.float32),
        horizon=np.asarray(horizon, np.float32),
        zenith=np.asarray(zenith, np.float32),
        fog=float(rng.uniform(*fog_range)),
        texture=_bake_textures(rng),
    )


def _quaternions(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """Unit quaternions ``[N, 4]`` (x, y, z, w) of the ZYX rotation yaw, then pitch, then roll."""
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    return np.stack(
        [
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
            cr * cp * cy + sr * sp * sy,
        ],
        axis=-1,
    )


def rotation_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix ``[3, 3]`` (columns: body axes in the world) of a unit quaternion (x, y, z, w)."""
    x, y, z, w = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def camera_path(frames: int, extent: float, rng: np.random.Generator, hard: bool = False) -> np.ndarray:
    """Smooth camera poses ``[frames, 7]`` (tx ty tz qx qy qz qw) inside the corridor, moving along x."""
    speed = rng.uniform(0.45, _MAX_SPEED) if hard else rng.uniform(0.2, 0.35)
    look, tilt, lean, bob = (0.4, 0.12, 0.1, 0.3) if hard else (0.15, 0.04, 0.02, 0.08)
    s = np.arange(frames) * speed
    forward = float(rng.choice([-1.0, 1.0]))
    x = s if forward > 0 else extent - s
    sway, wave, phase = rng.uniform(0.3, 1.0), rng.uniform(8.0, 20.0), rng.uniform(0, 2 * np.pi)
    y = rng.uniform(-1.0, 1.0) + sway * np.sin(2 * np.pi * s / wave + phase)
    dy = sway * 2 * np.pi / wave * np.cos(2 * np.pi * s / wave + phase)
    z = -(rng.uniform(1.3, 2.2) + bob * np.sin(2 * np.pi * s / rng.uniform(5.0, 10.0) + rng.uniform(0, 2 * np.pi)))

    def wobble(amplitude: float) -> np.ndarray:
        """A slow sinusoid of random period and phase."""
        return (
            amplitude
            * rng.uniform(0.5, 1.0)
            * np.sin(2 * np.pi * s / rng.uniform(6.0, 15.0) + rng.uniform(0, 2 * np.pi))
        )

    yaw = np.arctan2(dy, forward) + wobble(look)
    pitch = rng.uniform(-0.12, 0.02) + wobble(tilt)
    roll = wobble(lean)
    return np.concatenate([np.stack([x, y, z], axis=-1), _quaternions(yaw, pitch, roll)], axis=-1)


_CORNERS = np.array([[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], np.float32)
_EDGES = np.array([(i, i | 1 << bit) for i in range(8) for bit in range(3) if not i & 1 << bit]).T  # [2, 12]
_NEAR = 1e-2  # m: the part of an object closer to the camera plane than this is never tested


def _pixel_rects(
    lo: np.ndarray, hi: np.ndarray, origin: np.ndarray, rotation: np.ndarray, size: tuple[int, int]
) -> np.ndarray:
    """Pixel rectangles ``[K, 4]`` (row0, row1, col0, col1) that can see each box (clipped at the near plane).

    A box that no pixel can see gets an empty rectangle (row0 >= row1 or col0 >= col1).
    """
    height, width = size
    cam = (lo[:, None] + _CORNERS * (hi - lo)[:, None] - origin) @ rotation  # [K, 8, 3]: forward, right, down
    first, second = cam[:, _EDGES[0]], cam[:, _EDGES[1]]  # [K, 12, 3] edge end points
    with np.errstate(divide="ignore", invalid="ignore"):
        w = (_NEAR - first[..., :1]) / (second[..., :1] - first[..., :1])
    crossing = first + w * (second - first)  # where each edge meets the near plane
    points = np.concatenate([cam, crossing], axis=1)  # [K, 20, 3]
    front = cam[..., 0] > _NEAR
    valid = np.concatenate([front, front[:, _EDGES[0]] != front[:, _EDGES[1]]], axis=1)
    forward = np.where(valid, points[..., 0], 1.0)
    focal = width / 2
    u = width / 2 + focal * points[..., 1] / forward
    v = height / 2 + focal * points[..., 2] / forward
    rects = np.stack(
        [
            np.floor(np.where(valid, v, np.inf).min(axis=1)),
            np.ceil(np.where(valid, v, -np.inf).max(axis=1)) + 1,
            np.floor(np.where(valid, u, np.inf).min(axis=1)),
            np.ceil(np.where(valid, u, -np.inf).max(axis=1)) + 1,
        ],
        axis=1,
    )
    rects[~front.any(axis=1)] = 0
    return np.clip(rects, 0, [height, height, width, width]).astype(np.int64)


def _tile_noise(rng: np.random.Generator, octaves: int = 5) -> np.ndarray:
    """Tileable fractal value noise ``[_SIDE, _SIDE]`` in [0, 1], ``octaves`` doublings from 1 cycle per unit."""
    coords = (np.arange(_SIDE, dtype=np.float32) + 0.5) / _TEXELS
    value = np.zeros((_SIDE, _SIDE), np.float32)
    for octave in range(octaves):
        cells = _TILE << octave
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


def _bake_textures(rng: np.random.Generator) -> np.ndarray:
    """Mip pyramids of one tile of each pattern in ``_PATTERNS``, flattened pattern by pattern, level by level."""
    noise = _tile_noise(rng)
    v, u = np.meshgrid(*((np.arange(_SIDE, dtype=np.float32) + 0.5) / _TEXELS,) * 2, indexing="ij")
    row = np.floor(v)
    along = u / 2 + 0.5 * (row % 2)
    shade = rng.random((_TILE, _TILE // 2), dtype=np.float32)[
        row.astype(int), np.floor(along).astype(int) % (_TILE // 2)
    ]
    mortar = (along - np.floor(along) < 0.06) | (v - row < 0.1)
    motifs = {
        "bricks": np.where(mortar, 0.05, 0.35 + 0.5 * shade),
        "tiles": 0.2 + 0.6 * ((np.floor(u) + np.floor(v)) % 2),
        "stripes": np.where(u - np.floor(u) < 0.5, 0.85, 0.15),
    }
    levels = []
    for name in _PATTERNS:
        image = noise if name == "noise" else 0.7 * motifs[name] + 0.3 * noise
        for _ in range(_LEVELS):
            levels.append(image.ravel())
            image = image.reshape(len(image) // 2, 2, -1, 2).mean(axis=(1, 3)) if len(image) > 1 else image
    return np.concatenate(levels).astype(np.float32)


def _texture(
    texture: np.ndarray,
    pattern: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    texels: np.ndarray,
    dither: np.ndarray | None = None,
) -> np.ndarray:
    """Mip-mapped texture value in [0, 1] at (``u``, ``v``) for a footprint of ``texels`` per pixel.

    Trilinear, or with ``dither`` (per point, in [0, 1)) one bilinear sample of a level
    chosen by dithering between the two nearest, at half the cost.
    """
    lod = np.minimum(np.log2(np.maximum(texels, np.float32(1))), np.float32(_LEVELS - 1))
    base = pattern.astype(np.int32) * _PER_PATTERN

    def bilinear(level: np.ndarray) -> np.ndarray:
        """Bilinear sample of mip ``level`` (per point), wrapping around the tile."""
        side = _SIDE >> level
        scale = np.ldexp(np.float32(_TEXELS), -level)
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


def _intersect(
    scene: Scene, origin: np.ndarray, rotation: np.ndarray, rays: tuple[np.ndarray, ...], size: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest hit of every ray: ray parameter ``[H, W]``, object id (-1: sky), box face axis."""
    dx, dy, dz = rays
    first_pole = 1 + len(scene.box_lo)
    cx, cy, radius, tall = scene.poles.T
    bounds_lo = np.concatenate([scene.box_lo, np.stack([cx - radius, cy - radius, -tall], axis=-1)])
    bounds_hi = np.concatenate([scene.box_hi, np.stack([cx + radius, cy + radius, 0 * tall], axis=-1)])
    rects = [
        (slice(r0, r1), slice(c0, c1)) for r0, r1, c0, c1 in _pixel_rects(bounds_lo, bounds_hi, origin, rotation, size)
    ]
    with np.errstate(divide="ignore", invalid="ignore"):
        inverse = 1.0 / dx, 1.0 / dy, 1.0 / dz
        t_best = np.where(dz > 0, -origin[2] / dz, np.inf).astype(np.float32)  # the ground plane z = 0
        obj = np.where(dz > 0, 0, -1).astype(np.int32)
        face = np.zeros(size, np.int8)
        for k, (lo, hi, rect) in enumerate(zip(scene.box_lo, scene.box_hi, rects), start=1):
            if rect[0].start >= rect[0].stop or rect[1].start >= rect[1].stop:
                continue
            slabs = [((a - p) * inv[rect], (b - p) * inv[rect]) for a, b, p, inv in zip(lo, hi, origin, inverse)]
            entry = [np.minimum(t1, t2) for t1, t2 in slabs]
            near = np.maximum(np.maximum(entry[0], entry[1]), entry[2])
            far = np.minimum(np.minimum(*(np.maximum(t1, t2) for t1, t2 in slabs[:2])), np.maximum(*slabs[2]))
            best = t_best[rect]
            hit = (near <= far) & (near > 0) & (near < best)
            if hit.any():
                best[hit] = near[hit]
                obj[rect][hit] = k
                face[rect][hit] = np.where(near[hit] == entry[0][hit], 0, np.where(near[hit] == entry[1][hit], 1, 2))
        planar = dx * dx + dy * dy
        for k, ((px, py, r, h), rect) in enumerate(zip(scene.poles, rects[first_pole - 1 :]), start=first_pole):
            if rect[0].start >= rect[0].stop or rect[1].start >= rect[1].stop:
                continue
            ox, oy = origin[0] - px, origin[1] - py
            a = planar[rect]
            b = ox * dx[rect] + oy * dy[rect]
            disc = b * b - a * (ox * ox + oy * oy - r * r)
            t = (-b - np.sqrt(disc)) / a
            z = origin[2] + t * dz[rect]
            best = t_best[rect]
            hit = (disc > 0) & (t > 0) & (z > -h) & (z < 0) & (t < best)
            if hit.any():
                best[hit] = t[hit]
                obj[rect][hit] = k
    return t_best, obj, face


def _surfaces(
    scene: Scene, points: list[np.ndarray], d: list[np.ndarray], o: np.ndarray, face: np.ndarray
) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """Normals and texture coordinates (m) of hit points of objects ``o`` (ground, box faces, poles)."""
    first_pole = 1 + len(scene.box_lo)
    normal = [np.zeros_like(points[0]) for _ in range(3)]
    u, v = points[0].copy(), points[1].copy()  # ground: (x, y)
    normal[2][o == 0] = -1.0
    boxes = np.flatnonzero((o > 0) & (o < first_pole))
    axis = face[boxes]
    for a in range(3):  # x faces: (y, z); y faces: (x, z); z faces: (x, y)
        sel = boxes[axis == a]
        normal[a][sel] = -np.sign(d[a][sel])
        u[sel] = points[1 if a == 0 else 0][sel]
        v[sel] = points[1 if a == 2 else 2][sel]
    poles = np.flatnonzero(o >= first_pole)
    px, py, radius = scene.poles[o[poles] - first_pole, :3].T
    normal[0][poles] = (points[0][poles] - px) / radius
    normal[1][poles] = (points[1][poles] - py) / radius
    u[poles] = np.arctan2(normal[1][poles], normal[0][poles]) * radius
    v[poles] = points[2][poles]
    return normal, u, v


def render(
    scene: Scene, position: np.ndarray, rotation: np.ndarray, size: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """RGB uint8 ``[H, W, 3]`` and z-depth float32 ``[H, W]`` from a camera at ``position``, turned by ``rotation``."""
    height, width = size
    focal = width / 2
    origin = np.asarray(position, np.float32)
    rot = np.asarray(rotation, np.float32)
    right = (np.arange(width, dtype=np.float32) + 0.5 - width / 2) / focal
    down = (np.arange(height, dtype=np.float32) + 0.5 - height / 2) / focal
    # ray directions with forward component 1 in the body frame, so the ray parameter t is z-depth
    rays = tuple(r[0] + r[1] * right[None, :] + r[2] * down[:, None] for r in rot)
    t_best, obj, face = _intersect(scene, origin, rot, rays, size)

    norm = np.sqrt(rays[0] ** 2 + rays[1] ** 2 + rays[2] ** 2).ravel()
    elevation = np.sqrt(np.clip(-rays[2].ravel() / norm, 0.0, 1.0))
    color = scene.horizon[:, None] + (scene.zenith - scene.horizon)[:, None] * elevation  # [3, H*W], sky
    idx = np.flatnonzero(obj >= 0)
    o, t, norm = obj.ravel()[idx], t_best.ravel()[idx], norm[idx]
    d = [r.ravel()[idx] for r in rays]
    normal, u, v = _surfaces(scene, [p + t * c for p, c in zip(origin, d)], d, o, face.ravel()[idx])
    distance = t * norm
    cosine = np.abs(normal[0] * d[0] + normal[1] * d[1] + normal[2] * d[2]) / norm
    scale = scene.scale[o]
    texels = distance / focal / np.maximum(cosine, np.float32(0.2)) * (scale * _TEXELS)
    u, v = u * scale + scene.offset[o, 0], v * scale + scene.offset[o, 1]
    value = _texture(scene.texture, scene.pattern[o], u, v, texels)
    dither = np.tile(_BAYER, (height // 4 + 1, width // 4 + 1))[:height, :width].ravel()[idx]
    detail = _texture(scene.texture, np.zeros_like(o), u * _DETAIL, v * _DETAIL, texels * _DETAIL, dither)
    value = np.clip(value + 0.6 * (detail - 0.5), 0.0, 1.0)  # fine grain, gone where pixels are too coarse for it
    sun = np.clip(normal[0] * scene.sun[0] + normal[1] * scene.sun[1] + normal[2] * scene.sun[2], 0.0, 1.0)
    clear = np.exp(-distance / scene.fog)
    haze = 1 - clear
    for c, (dark, light) in enumerate(zip(scene.color_b.T, scene.color_a.T)):
        albedo = np.take(dark, o) + np.take(light - dark, o) * value
        color[c, idx] = albedo * (scene.ambient[c] + scene.sun_color[c] * sun) * clear + scene.horizon[c] * haze
    rgb = np.stack([(np.clip(c, 0.0, 1.0) * 255 + 0.5).astype(np.uint8) for c in color], axis=-1)
    depth = np.where(obj >= 0, np.minimum(t_best, SKY_DEPTH), SKY_DEPTH).astype(np.float32)
    return rgb.reshape(height, width, 3), depth


def generate_dataset(
    root: str | os.PathLike[str],
    envs: Sequence[str] = ENV_NAMES[:3],
    trajectories_per_env: int = 2,
    frames: int = 24,
    size: tuple[int, int] = (480, 640),
    difficulties: Sequence[str] = ("Easy",),
    seed: int = 0,
) -> list[Path]:
    """Render ``{root}/{env}/{difficulty}/P###/`` trajectories (images, depth, poses); returns their folders.

    ``size`` is (H, W). The same arguments write the same bytes.
    """
    height, width = size
    if height < 1 or width < 1 or frames < 1 or trajectories_per_env < 1 or seed < 0:
        raise ValueError("size, frames and trajectories_per_env must be positive and seed non-negative")
    bad = [e for e in envs if not e or "/" in e or e.startswith(".")] + [
        d for d in difficulties if d not in DIFFICULTIES
    ]
    if bad or len(set(envs)) != len(envs):
        raise ValueError(
            f"envs must be distinct folder names and difficulties among {DIFFICULTIES}; bad: {bad or 'duplicates'}"
        )
    extent = (frames - 1) * _MAX_SPEED
    written = []
    for env in envs:
        scene = make_scene(env, seed, extent)
        for difficulty in difficulties:
            for index in range(trajectories_per_env):
                folder = Path(root) / env / difficulty / f"P{index:03d}"
                (folder / "image_left").mkdir(parents=True, exist_ok=True)
                (folder / "depth_left").mkdir(exist_ok=True)
                poses = camera_path(frames, extent, _rng(seed, env, difficulty, index), hard=difficulty == "Hard")
                for frame, pose in enumerate(poses):
                    rgb, depth = render(scene, pose[:3], rotation_matrix(pose[3:]), (height, width))
                    Image.fromarray(rgb).save(folder / "image_left" / f"{frame:06d}_left.png", compress_level=1)
                    np.save(folder / "depth_left" / f"{frame:06d}_left_depth.npy", depth)
                lines = (" ".join(f"{v:.8e}" for v in pose) for pose in poses)
                (folder / "pose_left.txt").write_text("\n".join(lines) + "\n")
                written.append(folder)
    return written
