"""Runs a frozen teacher over image segments once and writes what distillation needs to a cache."""

from __future__ import annotations

import os
import queue
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader

from come_distill import __version__
from come_distill.backbones import Teacher, build
from come_distill.common.errors import UsageError
from come_distill.cache.format import SPLITS, CacheError
from come_distill.cache.writer import CacheWriter, build_lock
from come_distill.sources.images import SegmentFrames, collate_segments, to_unit_float
from come_distill.sources.datasets import (
    Segment,
    cap_segments,
    detect_layout,
    find_trajectories,
    make_segments,
    split_by_env,
    split_trajectories,
)
from come_distill.cache.plan import CachePlan, plan_cache

__all__ = [
    "BuildConfig",
    "BuildSummary",
    "EmptyCacheError",
    "build_cache",
    "check_space",
    "check_writable",
    "copy_to_host",
    "default_workers",
    "plan_build",
    "plan_segments",
    "pool_per_patch",
    "resolve_device",
]


def default_workers(wanted: int = 4) -> int:
    """`wanted` DataLoader workers, at most the CPUs this process may run on."""
    return max(0, min(wanted, len(os.sched_getaffinity(0))))


@dataclass
class BuildConfig:
    """Everything `come-cache` is asked to do (its flags, one field each)."""

    data: Path
    out: Path
    model: str = "vggt"
    checkpoint: str | None = None
    layers: Sequence[int] = (15,)
    targets: Sequence[str] = ("depth",)
    layout: str | None = None
    camera: str | None = None
    format: str = "wds"
    shard_bytes: int = 1 << 30
    feature_dtype: str = "float16"
    device: str = "auto"
    batch_size: int = 1
    workers: int = field(default_factory=default_workers)
    segment_length: int = 32
    frame_step: int = 1
    image_size: tuple[int, int] | None = None
    split: tuple[float, float, float] = (0.8, 0.1, 0.1)
    val_envs: Sequence[str] = ()
    test_envs: Sequence[str] = ()
    seed: int = 0
    max_segments: int | None = None
    strict: bool = False
    rank: int = 0
    world_size: int = 1
    overrides: dict[str, Any] = field(default_factory=dict)
    ignore_space: bool = False  # build even when the plan says --out lacks the room

    def check(self) -> None:
        """Refuse values that cannot work, before anything is built or written."""
        limits = {"batch_size": 1, "workers": 0, "segment_length": 1, "frame_step": 1, "shard_bytes": 1,
                  "world_size": 1}
        for name, low in limits.items():
            if getattr(self, name) < low:
                flag = "--shard-size" if name == "shard_bytes" else "--" + name.replace("_", "-")
                raise UsageError(f"{flag} must be at least {low}, got {getattr(self, name)}")
        for flag, values in (("--layer", list(self.layers)), ("--target", list(self.targets))):
            if len(set(values)) != len(values):
                raise UsageError(f"{flag} {' '.join(map(str, values))} names one more than once; give each once")
        if self.max_segments is not None and self.max_segments < 0:
            raise UsageError(f"--max-segments must be at least 0, got {self.max_segments}")
        if not 0 <= self.rank < self.world_size:
            raise UsageError(f"rank {self.rank} is not in 0..{self.world_size - 1} (world size {self.world_size})")


@dataclass
class BuildSummary:
    """What a build did, for the closing report."""

    written: int = 0
    resumed: int = 0
    skipped: list[dict[str, str]] = field(default_factory=list)
    not_followed: list[str] = field(default_factory=list)  # data paths read once only (symbolic links)
    repaired: list[str] = field(default_factory=list)  # listed shards found missing or damaged, rebuilt
    shards: int = 0
    bytes: int = 0
    frames: int = 0
    seconds: float = 0.0
    complete: bool = False


class EmptyCacheError(CacheError):
    """A build that ended with no segment in the cache (every one skipped)."""


def pool_per_patch(confidence: torch.Tensor, patch_size: int) -> torch.Tensor:
    """Average per-pixel confidence [B,S,H,W] over each patch -> [B,S,H/p,W/p] (DESIGN.md)."""
    b, s, h, w = confidence.shape
    pooled = F.avg_pool2d(confidence.reshape(b * s, 1, h, w).float(), patch_size)
    return pooled.reshape(b, s, h // patch_size, w // patch_size)


def copy_to_host(tensors: dict[str, dict[Any, torch.Tensor]]) -> tuple[dict[str, dict[Any, torch.Tensor]], Any]:
    """Host copies of `{group: {name: tensor}}` and a CUDA event that marks them done (None when they already are).

    From a GPU the copies go to pinned memory without waiting, so the teacher can start on the next
    batch while they run; whoever reads them first waits on the event.
    """
    flat = [t for group in tensors.values() for t in group.values()]
    if not any(t.is_cuda for t in flat):
        return {g: {k: t.cpu() for k, t in group.items()} for g, group in tensors.items()}, None
    def pinned(t: torch.Tensor) -> torch.Tensor:
        return torch.empty(t.shape, dtype=t.dtype, pin_memory=True).copy_(t, non_blocking=True)

    host = {g: {k: pinned(t) for k, t in group.items()} for g, group in tensors.items()}
    ready = torch.cuda.Event()
    ready.record()
    return host, ready


def resolve_device(device: str) -> torch.device:
    """`auto` = this process's GPU (LOCAL_RANK under torchrun) when there is one, else the CPU."""
    if device == "auto":
        device = f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}" if torch.cuda.is_available() else "cpu"
    try:
        resolved = torch.device(device)
    except RuntimeError as err:
        raise UsageError(f"--device {device!r} is not a device ({err}); use auto, cpu, cuda or cuda:N") from None
    if resolved.type == "cuda":
        if not torch.cuda.is_available():
            raise UsageError(f"--device {device}: this torch build or machine has no CUDA GPU; use --device cpu")
        if (resolved.index or 0) >= torch.cuda.device_count():
            raise UsageError(f"--device {device}: this machine has {torch.cuda.device_count()} CUDA GPU(s)")
    return resolved


def check_writable(out: Path) -> None:
    """Refuse an --out that cannot be created or written, before any work is done."""
    existing = Path(out).absolute()
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise UsageError(f"--out {out}: {existing} is a file, not a directory; choose another --out")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise UsageError(f"--out {out}: {existing} is not writable (permissions or a read-only disk); "
                         "choose a --out you can write to")


def plan_segments(cfg: BuildConfig, not_followed: list[str] | None = None) -> tuple[str, dict[str, list[Segment]]]:
    """The dataset layout and the segments of every split, deterministic for the seed.

    `not_followed` receives a line per data path read once only (a folder reached again through a link).
    """
    layout = cfg.layout or detect_layout(cfg.data)
    trajectories = find_trajectories(cfg.data, layout, cfg.camera, not_followed)
    if cfg.val_envs or cfg.test_envs:
        by_split = split_by_env(trajectories, {"val": list(cfg.val_envs), "test": list(cfg.test_envs)})
    else:
        by_split = split_trajectories(trajectories, cfg.split, cfg.seed)
    segments = {
        split: cap_segments(make_segments(trajs, cfg.segment_length, cfg.frame_step), cfg.max_segments, cfg.seed)
        for split, trajs in by_split.items()
    }
    keys = Counter(sample_key(seg.key) for segs in segments.values() for seg in segs)
    clashes = sorted(k for k, n in keys.items() if n > 1)
    if clashes:
        raise UsageError(
            f"segments {', '.join(clashes[:3])} come from different folders whose names differ only by '.' and '_' "
            "(webdataset keys turn '.' into '_'); rename one of them"
        )
    if not any(segments.values()):
        longest = max(len(t.frames) for t in trajectories)
        need = (cfg.segment_length - 1) * cfg.frame_step + 1
        raise UsageError(
            f"no segments: a segment of --segment-length {cfg.segment_length} with --frame-step {cfg.frame_step} "
            f"spans {need} frames, but the longest of the {len(trajectories)} trajectories under {cfg.data} has "
            f"{longest}{'' if cfg.max_segments != 0 else ' (and --max-segments is 0)'}; lower --segment-length "
            "or --frame-step"
        )
    return layout, segments


def _shape_settings(cfg: BuildConfig, teacher: Teacher) -> dict[str, Any]:
    """The manifest settings that fix the cache's size (the teacher's geometry and this build's flags)."""
    image_size = tuple(cfg.image_size or teacher.default_image_size)
    patch = teacher.patch_size
    if min(image_size) < 1 or image_size[0] % patch or image_size[1] % patch:
        raise ValueError(f"image size {image_size[0]}x{image_size[1]} is not a positive multiple of the patch size "
                         f"{patch}")
    return {
        "layers": sorted(int(x) for x in cfg.layers),
        "feature_dim": teacher.feature_dim,
        "patch_size": patch,
        "image_size": list(image_size),
        "grid": [image_size[0] // patch, image_size[1] // patch],
        "targets": list(cfg.targets),
        "feature_dtype": cfg.feature_dtype,
        "segment_length": cfg.segment_length,
        "format": cfg.format,
    }


def _geometry(cfg: BuildConfig) -> Teacher:
    """The preset's teacher on the meta device: its geometry without weights or memory (no download)."""
    with torch.device("meta"):
        try:
            return build(cfg.model, targets=list(cfg.targets), pretrained=False, **cfg.overrides)
        except TypeError:  # a preset without a random-weights switch (its weights are local)
            return build(cfg.model, checkpoint=cfg.checkpoint, targets=list(cfg.targets), **cfg.overrides)


def plan_build(cfg: BuildConfig, segments: dict[str, list[Segment]], teacher: Teacher | None = None) -> CachePlan:
    """What building `segments` will write at `cfg.out` and the room there, before any teacher work."""
    settings = _shape_settings(cfg, teacher or _geometry(cfg))
    return plan_cache(segments, settings, cfg.shard_bytes, cfg.out, cfg.world_size, key=lambda seg: sample_key(seg.key))


def check_space(plan: CachePlan) -> None:
    """Refuse a build whose plan does not fit the free space at --out."""
    if not plan.fits:
        raise UsageError(
            f"--out {plan.out} has {plan.free:,} bytes free, the cache needs {plan.needed:,} more "
            f"({plan.bytes:,} in all); free space, choose another --out, use --feature-dtype int8 or fewer "
            "--layer/--target/--max-segments, or pass --ignore-space to build anyway"
        )


def sample_key(key: str) -> str:
    """A segment's cache key; '.' (webdataset's field separator) in folder names becomes '_'."""
    return key.replace(".", "_")


class _Background:
    """Runs the cache writer's calls in order on one thread, so that the teacher never waits for the disk.

    The first error stops the work and is raised in the caller at its next `put` or at `close`.
    """

    def __init__(self, depth: int = 4) -> None:
        self._queue: queue.Queue = queue.Queue(maxsize=depth)
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, daemon=True, name="come-cache-writer")
        self._thread.start()

    def _run(self) -> None:
        while (item := self._queue.get()) is not None:
            if self._error is None:
                fn, args = item
                try:
                    fn(*args)
                except BaseException as err:  # re-raised in the caller
                    self._error = err

    def put(self, fn: Callable[..., None], *args: Any) -> None:
        if self._error is not None:
            raise self._error
        self._queue.put((fn, args))

    def close(self, raise_error: bool = True) -> None:
        self._queue.put(None)
        self._thread.join()
        if raise_error and self._error is not None:
            raise self._error


def build_cache(
    cfg: BuildConfig, progress: Callable[[int, int, str], None] | None = None, teacher: Teacher | None = None,
    on_plan: Callable[[CachePlan], None] | None = None,
) -> BuildSummary:
    """Build (or resume) the cache described by `cfg`; returns what was done.

    `teacher` plugs in a ready model (e.g. a `GenericTeacher` around Pi3, MapAnything or Depth Anything 3
    from their own packages); by default the `cfg.model` preset is built. The teacher is built and the
    layers checked before anything is written, so a wrong checkpoint or layer leaves no cache behind.
    `progress(done, total, key)` is called after every segment. The plan (`plan_build`) goes to `on_plan`
    before the teacher is built; a build that does not fit the free space stops unless `cfg.ignore_space`.
    """
    cfg.check()
    check_writable(cfg.out)
    device = resolve_device(cfg.device)
    not_followed: list[str] = []
    layout, segments = plan_segments(cfg, not_followed)
    plan = plan_build(cfg, segments, teacher)
    if on_plan is not None:
        on_plan(plan)
    if not cfg.ignore_space:
        check_space(plan)
    if teacher is None:
        teacher = build(cfg.model, checkpoint=cfg.checkpoint, targets=list(cfg.targets), **cfg.overrides)
    teacher.check_layers(list(cfg.layers))
    teacher.check_targets(list(cfg.targets))
    teacher = teacher.to(device)
    header = {
        "backbone": teacher.describe(),
        **_shape_settings(cfg, teacher),
        "frame_step": cfg.frame_step,
        "source": {
            "dataset": layout,
            "root": str(Path(cfg.data).resolve()),
            "camera": cfg.camera,
            "split": {"fractions": list(cfg.split), "val_envs": list(cfg.val_envs),
                      "test_envs": list(cfg.test_envs), "seed": cfg.seed},
            "max_segments": cfg.max_segments,
            "counts": {split: len(segs) for split, segs in segments.items()},
        },
    }
    with build_lock(cfg.out, None if cfg.world_size == 1 else cfg.rank):
        writer = CacheWriter(cfg.out, header, cfg.shard_bytes, cfg.rank, cfg.world_size, tool_version=__version__)
        summary = BuildSummary(not_followed=not_followed, repaired=writer.repaired)
        _write_segments(cfg, teacher, device, writer, segments, summary, progress)
    if summary.skipped and not summary.written and not summary.resumed:
        reasons = "; ".join(f"{s['key']}: {s['reason']}" for s in summary.skipped[:2])
        raise EmptyCacheError(
            f"no segment could be cached: all {len(summary.skipped)} were skipped ({reasons}"
            f"{', ...' if len(summary.skipped) > 2 else ''}); fix the frames and re-run"
        )
    return summary


def _write_segments(cfg: BuildConfig, teacher: Teacher, device: torch.device, writer: CacheWriter,
                    segments: dict[str, list[Segment]], summary: BuildSummary,
                    progress: Callable[[int, int, str], None] | None) -> None:
    """Run the teacher over this rank's segments not yet cached and write them; fills in `summary`."""
    image_size, patch = tuple(writer.header["image_size"]), teacher.patch_size
    mine = [(split, seg) for split in SPLITS for i, seg in enumerate(segments[split]) if i % cfg.world_size == cfg.rank]
    todo = [(split, seg) for split, seg in mine if sample_key(seg.key) not in writer.done]
    summary.resumed = len(mine) - len(todo)
    split_of = {sample_key(seg.key): split for split, seg in todo}

    loader = DataLoader(
        SegmentFrames([seg for _, seg in todo], image_size, patch), batch_size=cfg.batch_size,
        num_workers=cfg.workers, collate_fn=collate_segments, pin_memory=device.type == "cuda",
    )
    start = time.perf_counter()
    background = _Background()
    done = 0

    def skip(key: str, reason: str) -> None:
        if cfg.strict:
            raise RuntimeError(f"segment {key}: {reason} (--strict makes this fatal; drop it to skip such segments)")
        writer.skip(key, reason)

    def count(key: str) -> None:
        nonlocal done
        done += 1
        if progress:
            progress(done, len(todo), key)

    def store(keys: list[str], host: dict[str, dict[Any, torch.Tensor]], ready: Any, thumbs: np.ndarray,
              metas: list[dict[str, Any]]) -> None:
        """On the writer thread: wait for the batch's device-to-host copies, then write or skip each segment."""
        if ready is not None:
            ready.synchronize()
        features = {layer: f.numpy() for layer, f in host["features"].items()}
        pooled = {t: c.numpy() for t, c in host["confidence"].items()}
        for i, key in enumerate(keys):
            bad = [t for t, c in pooled.items() if not np.isfinite(c[i]).all()]
            if bad:
                skip(key, f"non-finite teacher confidence ({', '.join(bad)})")
            else:
                writer.write(split_of[key], key, {layer: f[i] for layer, f in features.items()},
                             {t: c[i] for t, c in pooled.items()}, thumbs[i], metas[i])
                summary.written += 1
                summary.frames += thumbs.shape[1]
            count(key)

    def fail(errors: list[dict[str, str]]) -> None:
        for failed in errors:
            skip(sample_key(failed["key"]), failed["error"])
            count(sample_key(failed["key"]))

    dtype = torch.float32 if cfg.feature_dtype == "float32" else torch.float16  # the writer makes int8
    try:
        for batch in loader:
            if batch["errors"]:
                background.put(fail, batch["errors"])
            if batch["images"] is None:
                continue
            images = to_unit_float(batch["images"].to(device, non_blocking=True))
            out = teacher(images, layers=list(cfg.layers), targets=list(cfg.targets))
            host, ready = copy_to_host({
                "features": {layer: f.to(dtype) for layer, f in out.features.items()},
                "confidence": {t: pool_per_patch(c, patch) for t, c in out.confidence.items()},
            })
            background.put(store, [sample_key(k) for k in batch["keys"]], host, ready, batch["thumbs"].numpy(),
                           batch["meta"])
        background.close()
    except BaseException:
        background.close(raise_error=False)
        writer.abort()
        raise
    cached = summary.written + summary.resumed
    manifest = writer.close(complete=cached > 0)
    summary.seconds = time.perf_counter() - start
    summary.complete = bool(manifest.get("complete"))
    summary.skipped = list(manifest["skipped"])
    shards = [s for split in manifest["splits"].values() for s in split["shards"]]
    summary.shards, summary.bytes = len(shards), sum(s["bytes"] for s in shards)
