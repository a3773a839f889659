"""Scenes and camera paths: the geometry, materials and light of one env, and smooth poses through it.

A scene is textured ground, textured boxes (buildings, crates, walls), thin structures
(poles, rails, beams) and a sky; its kind (street, field, yard), lighting and materials
are drawn from the seed and the env name. Cameras move forward along a free corridor
``|y| < 3.5 m`` with smooth sinusoidal sway, yaw, pitch and roll; ``hard`` paths move
faster and turn more.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

from come_distill.demo.synthetic.texture import PATTERNS, TILE, bake_textures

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
_LANE = 3.5  # half-width (m) of the corridor kept free for the cameras
MAX_SPEED = 0.7  # m per frame, the fastest (Hard) trajectories
_LIGHTS = {  # sun elevation range (deg), sun colour, ambient, sky horizon, sky zenith, fog distance range (m)
    "noon": ((55, 75), (0.75, 0.72, 0.66), (0.38, 0.4, 0.45), (0.86, 0.9, 0.95), (0.42, 0.62, 0.93), (150, 300)),
    "evening": ((8, 20), (0.9, 0.66, 0.42), (0.42, 0.39, 0.48), (1.0, 0.8, 0.6), (0.5, 0.58, 0.85), (90, 180)),
    "overcast": ((40, 70), (0.25, 0.25, 0.25), (0.62, 0.62, 0.64), (0.86, 0.87, 0.89), (0.74, 0.76, 0.8), (60, 120)),
}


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
    pattern: np.ndarray  # [1+K+P] index into texture.PATTERNS
    offset: np.ndarray  # [1+K+P, 2] texture offset (units), so objects show different parts of the tile
    sun: np.ndarray  # [3] unit vector towards the sun
    sun_color: np.ndarray  # [3]
    ambient: np.ndarray  # [3]
    horizon: np.ndarray  # [3] sky (and haze) colour at the horizon
    zenith: np.ndarray  # [3] sky colour straight up
    fog: float  # haze distance (m): at that distance 63% of a surface's colour is haze
    texture: np.ndarray  # float32 mip pyramids of the patterns, see texture.bake_textures


def seeded_rng(seed: int, *names: str | int) -> np.random.Generator:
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
    rng = seeded_rng(seed, env)
    kind = SCENE_KINDS[int(rng.integers(len(SCENE_KINDS)))]
    light = list(_LIGHTS)[int(rng.integers(len(_LIGHTS)))]
    elevation_range, sun_color, ambient, horizon, zenith, fog_range = _LIGHTS[light]
    boxes, poles = _BUILDERS[kind](rng, 0.0, extent)
    box = np.asarray(boxes, dtype=np.float32).reshape(-1, 6)
    pole = np.asarray(poles, dtype=np.float32).reshape(-1, 4)
    n = 1 + len(box) + len(pole)
    tone = rng.uniform(0.35, 0.85, size=(n, 1)) * rng.uniform(0.75, 1.0, size=(n, 3))
    pattern = rng.integers(len(PATTERNS), size=n)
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
        offset=rng.uniform(0.0, TILE, size=(n, 2)).astype(np.float32),
        sun=sun.astype(np.float32),
        sun_color=np.asarray(sun_color, np.float32) * tint.astype(np.float32),
        ambient=np.asarray(ambient, np.float32),
        horizon=np.asarray(horizon, np.float32),
        zenith=np.asarray(zenith, np.float32),
        fog=float(rng.uniform(*fog_range)),
        texture=bake_textures(rng),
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
    speed = rng.uniform(0.45, MAX_SPEED) if hard else rng.uniform(0.2, 0.35)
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
