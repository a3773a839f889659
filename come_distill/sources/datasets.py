"""Image sources: find trajectories of frames on disk, cut them into segments, split them.

Three layouts are read (``detect_layout`` picks one, ``layout=`` overrides):

- ``tartanair_v1``: ``{env}/{Easy,Hard}/P###/image_left/######_left.png``, also with
  wrapper levels between the env and the difficulty (``{env}/{env}/Easy/...``,
  ``{env}/Data/Easy/...``) and with the root itself being one env folder.
- ``tartanair_v2``: ``{env}/Data_{easy,hard}/P###/image_lcam_front/######_lcam_front.png``,
  any camera (``camera="lcam_left"`` reads ``image_lcam_left``), same wrapper levels.
- ``folders``: every directory that directly holds png/jpg/jpeg frames is one
  sequence (``root/seqA/*.png``, ``root/city/seqA/*.png``, or the root itself).

Names in trajectory and segment keys:

- TartanAir: env is the nearest folder above the difficulty folder that is not a
  wrapper (``Data``), which is the root's own name when the root is one env; difficulty is ``Easy`` or ``Hard`` in
  both versions (v2's ``Data_easy`` becomes ``Easy``); name is the ``P###`` folder.
- folders: env is the path from the root to the sequence's parent with ``/``
  replaced by ``__`` (``folders`` when the sequence sits directly under the root),
  difficulty is ``-``, name is the sequence folder's name.

Frames are sorted naturally (``2.png`` before ``10.png``); a frame's index is its
position in that order. Everything returned is sorted by key, so results never
depend on the order the filesystem lists entries in.
"""

from __future__ import annotations

import hashlib
import os
import re
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from itertools import pairwise
from pathlib import Path
from typing import Literal, TypeVar, get_args

Layout = Literal["tartanair_v1", "tartanair_v2", "folders"]
LAYOUTS: tuple[Layout, ...] = get_args(Layout)
SPLITS: tuple[str, str, str] = ("train", "val", "test")
IMAGE_SUFFIXES = frozenset({".png", ".jpg", ".jpeg"})
DEFAULT_CAMERAS: dict[str, str] = {"tartanair_v1": "left", "tartanair_v2": "lcam_front"}
FOLDERS_ENV = "folders"
FOLDERS_DIFFICULTY = "-"

_MAX_DEPTH = 6  # directory levels searched below the root
_WRAPPERS = frozenset({"data"})  # folder names between env and difficulty that are not the env
_DIFFICULTIES: dict[str, dict[str, str]] = {
    "tartanair_v1": {"easy": "Easy", "hard": "Hard"},
    "tartanair_v2": {"data_easy": "Easy", "data_hard": "Hard"},
}
_EXAMPLES: dict[str, tuple[str, ...]] = {
    "tartanair_v1": (
        "{env}/Easy/P000/image_left/000000_left.png",
        "{env}/{env}/Hard/P001/image_left/000000_left.png",
        "{env}/Data/Easy/P000/image_left/000000_left.png",
    ),
    "tartanair_v2": ("{env}/Data_easy/P000/image_lcam_front/000000_lcam_front.png",),
    "folders": ("{sequence}/000001.jpg", "{group}/{sequence}/frame_0001.png"),
}

T = TypeVar("T")


class LayoutError(ValueError):
    """The data root holds no trajectories of a layout this module reads (or is ambiguous)."""


@dataclass(frozen=True)
class Trajectory:
    """One sequence of frames, in order."""

    env: str
    difficulty: str
    name: str
    frames: tuple[Path, ...]

    @property
    def key(self) -> str:
        """``{env}/{difficulty}/{name}``, unique within one data root."""
        return f"{self.env}/{self.difficulty}/{self.name}"


@dataclass(frozen=True)
class Segment:
    """S frames of one trajectory; the unit the cache stores and the model trains on."""

    env: str
    difficulty: str
    trajectory: str
    start: int
    indices: tuple[int, ...]
    frames: tuple[Path, ...]

    @property
    def trajectory_key(self) -> str:
        """Key of the trajectory this segment was cut from."""
        return f"{self.env}/{self.difficulty}/{self.trajectory}"

    @property
    def key(self) -> str:
        """``{env}/{difficulty}/{trajectory}/{start:06d}``, the cache's sample key."""
        return f"{self.trajectory_key}/{self.start:06d}"


def natural_key(name: str) -> tuple[tuple[str | int, ...], str]:
    """Sort key that orders embedded numbers numerically (``f2`` before ``f10``)."""
    parts = re.split(r"(\d+)", name)
    return tuple(int(p) if i % 2 else p.lower() for i, p in enumerate(parts)), name


def _subdirs(path: Path) -> list[Path]:
    """Non-hidden sub-directories of ``path``, sorted by name."""
    with os.scandir(path) as it:
        names = [e.name for e in it if e.is_dir() and not e.name.startswith(".")]
    return [path / n for n in sorted(names)]


def _images(path: Path) -> tuple[Path, ...]:
    """Image files directly in ``path``, in natural order."""
    with os.scandir(path) as it:
        names = [
            e.name
            for e in it
            if e.is_file() and not e.name.startswith(".") and Path(e.name).suffix.lower() in IMAGE_SUFFIXES
        ]
    return tuple(path / n for n in sorted(names, key=natural_key))


def _find_dirs(
    root: Path, is_target: Callable[[Path], bool], skipped: list[str] | None = None
) -> list[Path]:
    """Directories under ``root`` (itself included) for which ``is_target`` holds, not searching inside them.

    Symbolic links are followed, but no directory twice (by real path), so a link loop or a second
    link to the same folder adds nothing; each path not entered is noted in ``skipped``.
    """
    found: list[Path] = []
    seen: dict[str, Path] = {}
    stack = [(root, 0)]
    while stack:
        path, depth = stack.pop()
        real = os.path.realpath(path)
        if real in seen:
            if skipped is not None:
                skipped.append(f"{path}: same folder as {seen[real]} (a symbolic link), searched once")
            continue
        seen[real] = path
        if is_target(path):
            found.append(path)
        elif depth < _MAX_DEPTH:
            stack.extend((d, depth + 1) for d in reversed(_subdirs(path)))
    return sorted(found)


def _check_root(root: str | os.PathLike[str]) -> Path:
    """The root as a Path; a clear error when it is missing or not a directory."""
    path = Path(root)
    if not path.exists():
        raise FileNotFoundError(f"data root {path} does not exist")
    if not path.is_dir():
        raise NotADirectoryError(f"data root {path} is not a directory")
    return path


def _difficulty_dirs(root: Path, skipped: list[str] | None = None) -> dict[str, list[Path]]:
    """TartanAir difficulty folders holding at least one ``P*/image_*`` folder, per layout (one search for both)."""
    names = {name: layout for layout, table in _DIFFICULTIES.items() for name in table}
    found: dict[str, list[Path]] = {layout: [] for layout in _DIFFICULTIES}
    for d in _find_dirs(root, lambda p: p.name.lower() in names, skipped):
        if any(c.name.startswith("image_") for t in _subdirs(d) for c in _subdirs(t)):
            found[names[d.name.lower()]].append(d)
    return found


def _tartanair_env(difficulty_dir: Path) -> str:
    """Nearest non-wrapper folder above the difficulty folder (may be the root or above it)."""
    for parent in Path(os.path.abspath(difficulty_dir)).parents:
        if parent.name and parent.name.lower() not in _WRAPPERS:
            return parent.name
    raise LayoutError(f"no env folder above {difficulty_dir}")


def _tartanair_trajectories(root: Path, layout: str, camera: str, skipped: list[str]) -> list[Trajectory]:
    """All TartanAir trajectories of ``camera``; errors name the cameras that are there instead."""
    names = _DIFFICULTIES[layout]
    found: list[Trajectory] = []
    cameras: set[str] = set()
    for d in _difficulty_dirs(root, skipped)[layout]:
        env = _tartanair_env(d)
        for traj in _subdirs(d):
            cameras.update(c.name[len("image_") :] for c in _subdirs(traj) if c.name.startswith("image_"))
            image_dir = traj / f"image_{camera}"
            frames = _images(image_dir) if image_dir.is_dir() else ()
            if frames:
                found.append(Trajectory(env, names[d.name.lower()], traj.name, frames))
    if not found:
        raise LayoutError(
            f"no {layout} frames for camera {camera!r} (P*/image_{camera}/) under {root}; "
            f"cameras found: {', '.join(sorted(cameras)) or 'none'}"
        )
    return found


def _folder_trajectories(root: Path, skipped: list[str]) -> list[Trajectory]:
    """Every directory that directly holds frames, as one sequence."""
    found = []
    for d in _find_dirs(root, lambda p: bool(_images(p)), skipped):
        parents = d.relative_to(root).parts[:-1]
        env = "__".join(parents) if parents else FOLDERS_ENV
        found.append(Trajectory(env, FOLDERS_DIFFICULTY, Path(os.path.abspath(d)).name, _images(d)))
    return found


def _no_trajectories(root: Path) -> LayoutError:
    """The error for a root where no layout matches, listing what is looked for."""
    lines = [f"no trajectories found under {root}; looked for these layouts:"]
    for layout in LAYOUTS:
        lines.append(f"  {layout}: " + ", ".join(_EXAMPLES[layout]))
    lines.append(f"(frames: {', '.join(sorted(IMAGE_SUFFIXES))}; searched {_MAX_DEPTH} levels deep)")
    return LayoutError("\n".join(lines))


def detect_layout(root: str | os.PathLike[str]) -> Layout:
    """Which layout ``root`` holds: TartanAir v1, v2, or else plain folders of frames."""
    path = _check_root(root)
    tartanair = [layout for layout, dirs in _difficulty_dirs(path).items() if dirs]
    if len(tartanair) > 1:
        raise LayoutError(f"{path} holds both TartanAir v1 and v2 trajectories; pass layout= to choose one")
    if tartanair:
        return tartanair[0]
    if _find_dirs(path, lambda p: bool(_images(p))):
        return "folders"
    raise _no_trajectories(path)


def _unique_frames(found: list[Trajectory], skipped: list[str]) -> list[Trajectory]:
    """The trajectories whose frame folder (by real path) no earlier one had; the others noted in ``skipped``."""
    first: dict[str, Trajectory] = {}
    for traj in found:
        real = os.path.realpath(traj.frames[0].parent)
        if real in first:
            skipped.append(f"{traj.key}: same frames as {first[real].key} (a symbolic link), cached once")
        else:
            first[real] = traj
    return list(first.values())


def find_trajectories(
    root: str | os.PathLike[str],
    layout: Layout | None = None,
    camera: str | None = None,
    skipped: list[str] | None = None,
) -> list[Trajectory]:
    """All trajectories under ``root``, sorted by key; ``camera`` defaults to ``left`` (v1) / ``lcam_front`` (v2).

    A folder reached twice through symbolic links is read once; ``skipped`` receives a line per path
    that was not read for that reason.
    """
    path = _check_root(root)
    layout = layout or detect_layout(path)
    if layout not in LAYOUTS:
        raise ValueError(f"unknown layout {layout!r}; choose one of {', '.join(LAYOUTS)}")
    notes: list[str] = []
    if layout == "folders":
        if camera is not None:
            raise ValueError("camera= applies to the TartanAir layouts only")
        found = _folder_trajectories(path, notes)
        if not found:
            raise _no_trajectories(path)
    else:
        found = _tartanair_trajectories(path, layout, camera or DEFAULT_CAMERAS[layout], notes)
    found.sort(key=lambda t: t.key)
    found = _unique_frames(found, notes)
    if skipped is not None:
        skipped.extend(dict.fromkeys(notes))
    duplicates = sorted({a.key for a, b in pairwise(found) if a.key == b.key})
    if duplicates:
        raise LayoutError(f"trajectory keys occur more than once under {path}: {', '.join(duplicates)}")
    return found


def make_segments(
    trajectories: Iterable[Trajectory], length: int, frame_step: int = 1, stride: int | None = None
) -> list[Segment]:
    """Segments of ``length`` frames ``frame_step`` apart, starts ``stride`` apart (default: no overlap).

    Trailing frames that do not fill a whole segment are dropped. Sorted by key.
    """
    if length < 1:
        raise ValueError(f"segment length must be >= 1, got {length}")
    if frame_step < 1:
        raise ValueError(f"frame_step must be >= 1, got {frame_step}")
    stride = length * frame_step if stride is None else stride
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    span = (length - 1) * frame_step
    segments = []
    for traj in sorted(trajectories, key=lambda t: t.key):
        for start in range(0, len(traj.frames) - span, stride):
            indices = tuple(range(start, start + span + 1, frame_step))
            frames = tuple(traj.frames[i] for i in indices)
            segments.append(Segment(traj.env, traj.difficulty, traj.name, start, indices, frames))
    return segments


def _seeded_order(items: Iterable[T], key: Callable[[T], str], seed: int) -> list[T]:
    """A shuffle fixed by ``seed`` and the items' keys alone (stable across Python versions and input order)."""
    return sorted(items, key=lambda x: (hashlib.sha256(f"{seed}:{key(x)}".encode()).digest(), key(x)))


def _split_counts(n: int, fractions: Sequence[float]) -> list[int]:
    """Integer sizes summing to ``n``, near ``fractions``; each positive fraction gets >= 1 when ``n`` allows."""
    targets = [f * n for f in fractions]
    counts = [int(t) for t in targets]
    positive = [i for i, f in enumerate(fractions) if f > 0]
    if n >= len(positive):
        for i in positive:
            counts[i] = max(counts[i], 1)
    while sum(counts) < n:  # grow the split furthest below its target (ties: earlier split)
        i = max(positive, key=lambda j: (targets[j] - counts[j], -j))
        counts[i] += 1
    while sum(counts) > n:  # shrink the split furthest above its target that keeps >= 1
        i = max((j for j in positive if counts[j] > 1), key=lambda j: (counts[j] - targets[j], -j))
        counts[i] -= 1
    return counts


def split_trajectories(
    trajectories: Iterable[Trajectory], fractions: Sequence[float] = (0.8, 0.1, 0.1), seed: int = 0
) -> dict[str, list[Trajectory]]:
    """Train/val/test by whole trajectories, deterministic for ``seed``.

    ``fractions`` (train, val, test) must be >= 0 and sum to 1; a zero fraction gives
    an empty split. Every split with a positive fraction is non-empty when there
    are at least as many trajectories as such splits. Each split is sorted by key.
    """
    if len(fractions) != len(SPLITS) or any(f < 0 for f in fractions) or abs(sum(fractions) - 1) > 1e-6:
        raise ValueError(
            f"fractions must be three non-negative numbers (train, val, test) summing to 1, got {fractions}"
        )
    order = _seeded_order(trajectories, lambda t: t.key, seed)
    result: dict[str, list[Trajectory]] = {}
    start = 0
    for split, count in zip(SPLITS, _split_counts(len(order), fractions)):
        result[split] = sorted(order[start : start + count], key=lambda t: t.key)
        start += count
    return result


def split_by_env(trajectories: Iterable[Trajectory], envs: Mapping[str, Sequence[str]]) -> dict[str, list[Trajectory]]:
    """Train/val/test by environment: ``envs`` names the val and test envs, the rest train."""
    trajectories = sorted(trajectories, key=lambda t: t.key)
    unknown_splits = set(envs) - {"val", "test"}
    if unknown_splits:
        raise ValueError(f"split_by_env takes 'val' and 'test' only, got {sorted(unknown_splits)}")
    present = sorted({t.env for t in trajectories})
    chosen = [e for split in ("val", "test") for e in envs.get(split, ())]
    unknown = sorted(set(chosen) - set(present))
    if unknown:
        raise ValueError(f"unknown env(s) {', '.join(unknown)}; envs found: {', '.join(present) or 'none'}")
    twice = sorted({e for e in chosen if chosen.count(e) > 1})
    if twice:
        raise ValueError(f"env(s) {', '.join(twice)} given for more than one split")
    split_of = {e: split for split in ("val", "test") for e in envs.get(split, ())}
    return {split: [t for t in trajectories if split_of.get(t.env, "train") == split] for split in SPLITS}


def cap_segments(segments: Iterable[Segment], max_segments: int | None, seed: int = 0) -> list[Segment]:
    """At most ``max_segments`` segments, a seeded choice spread over all trajectories; sorted by key."""
    segments = list(segments)
    if max_segments is not None:
        if max_segments < 0:
            raise ValueError(f"max_segments must be >= 0, got {max_segments}")
        segments = _seeded_order(segments, lambda s: s.key, seed)[:max_segments]
    return sorted(segments, key=lambda s: s.key)
