"""What a `come-cache` build will write, computed before any teacher work: segments, frames, bytes, free space.

Tar shards are predicted to the byte up to the `meta.json` members (their frame sizes are read with the
frames: a guess that rounds into the same 512-byte blocks as a rule), the manifest to a few per cent.
HDF5 adds chunk indexes and object headers that h5py lays out itself: that estimate adds a measured
allowance per dataset (within 1% of real builds in tests/cache/test_cache_plan.py).
"""

from __future__ import annotations

import functools
import io
import json
import math
import shutil
import tarfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import webdataset as wds

from come_distill.cache.format import CacheSettings, confidence_field, feature_field, scale_field
from come_distill.sources.datasets import Segment
from come_distill.sources.images import default_thumb_size

__all__ = ["CachePlan", "plan_cache", "sample_arrays", "free_bytes"]

_BLOCK = tarfile.BLOCKSIZE
# HDF5, measured with h5py 3: object header and chunk index per dataset; one chunk of 64 string references.
_H5_DATASET, _H5_STRING_CHUNK = 4_608, 64 * 16
_MANIFEST_HEADER = 2_048  # the manifest's settings (backbone, grid, source, ...) around its shard lists


@dataclass(frozen=True)
class CachePlan:
    """The predicted size of a build, and the room for it at `--out`."""

    out: str
    segments: dict[str, int]
    frames: int
    shards: int
    bytes: int
    existing: int
    free: int | None
    feature_dtype: str
    format: str

    @property
    def needed(self) -> int:
        """Bytes still to write (a resumed build already holds `existing`)."""
        return max(0, self.bytes - self.existing)

    @property
    def fits(self) -> bool:
        return self.free is None or self.needed <= self.free

    def lines(self) -> list[str]:
        """The plan as the lines `come-cache` prints."""
        per_split = ", ".join(f"{split} {n}" for split, n in self.segments.items())
        free = "unknown" if self.free is None else _size(self.free)
        return [
            f"plan: {sum(self.segments.values())} segments ({per_split}), {self.frames} frames",
            f"plan: {self.shards} {self.format} shard(s) of {self.feature_dtype} features, {_size(self.bytes)} "
            f"({self.bytes:,} bytes)" + (f"; {_size(self.existing)} already at --out" if self.existing else ""),
            f"plan: free at {self.out}: {free}" + ("" if self.fits else f", {_size(self.needed)} needed: SHORT"),
        ]


def _size(n: int) -> str:
    for unit, scale in (("TB", 10**12), ("GB", 10**9), ("MB", 10**6), ("kB", 10**3)):
        if n >= scale:
            return f"{n / scale:.2f} {unit}"
    return f"{n} B"


def sample_arrays(settings: CacheSettings) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """Shape and dtype of each array field of one segment, as `CacheWriter` stores them."""
    s, (h, w), c = settings.segment_length, settings.grid, settings.feature_dim
    int8 = settings.feature_dtype == "int8"
    arrays: dict[str, tuple[tuple[int, ...], np.dtype]] = {}
    for layer in settings.layers:
        arrays[feature_field(layer)] = ((s, h, w, c), np.dtype(settings.feature_dtype))
        if int8:
            arrays[scale_field(layer)] = ((s, h, w, 1), np.dtype(np.float16))
    for target in settings.targets:
        arrays[confidence_field(target)] = ((s, h, w), np.dtype(np.float32))
    thumb = default_thumb_size(settings.image_size, settings.patch_size)
    arrays["thumb"] = ((s, *thumb, 3), np.dtype(np.uint8))
    return arrays


def _npy_bytes(shape: tuple[int, ...], dtype: np.dtype) -> int:
    """Size of `np.save` of such an array: its header (written for real) plus the data."""
    buffer = io.BytesIO()
    header = {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False, "shape": shape}
    np.lib.format.write_array_header_1_0(buffer, header)
    return buffer.tell() + math.prod(shape) * dtype.itemsize


def _meta_json(segment: Segment) -> bytes:
    """The segment's `meta.json`, with source sizes guessed as four-digit numbers (they are read with the frames)."""
    meta = {"frames": [str(p) for p in segment.frames], "indices": list(segment.indices),
            "source_sizes": [[1000, 1000]] * len(segment.frames)}
    return json.dumps(meta, sort_keys=True).encode()


@functools.lru_cache(maxsize=None)
def _tar_header(name_bytes: int) -> int:
    """Header bytes of a member with a name this long, as `CacheWriter` writes it (measured: PAX records vary)."""
    suffix = "x.npy"
    buffer = io.BytesIO()
    writer = wds.TarWriter(buffer, mtime=1.0)  # as cache_writer._TarShard
    writer.write({"__key__": "k" * max(1, name_bytes - len(suffix) - 1), suffix: b""})
    writer.close()
    buffer.seek(0)
    with tarfile.open(fileobj=buffer, mode="r:") as tar:
        member = tar.next()
        return member.offset_data - member.offset


def _tar_member(name: str, size: int) -> int:
    """A member's bytes in a tar: its header blocks and its data padded to whole blocks."""
    return _tar_header(len(name.encode())) + -(-size // _BLOCK) * _BLOCK


def _tar_shard(samples: list[tuple[str, Segment]], arrays: dict[str, int]) -> int:
    body = sum(
        sum(_tar_member(f"{key}.{field}.npy", n) for field, n in arrays.items())
        + _tar_member(f"{key}.meta.json", len(_meta_json(segment)))
        for key, segment in samples
    )
    record = tarfile.RECORDSIZE  # the end-of-archive blocks, padded to a whole record
    return -(-(body + 2 * _BLOCK) // record) * record


def _h5_shard(samples: list[tuple[str, Segment]], arrays: dict[str, int]) -> int:
    data = sum(arrays.values()) * len(samples)
    strings = sum(len(key) + len(_meta_json(segment)) for key, segment in samples)
    string_chunks = 2 * -(-len(samples) // 64) * _H5_STRING_CHUNK  # `__key__` and `meta`
    return _H5_DATASET * (len(arrays) + 2) + data + strings + string_chunks


def _manifest_bytes(chunks: list[list[tuple[str, Segment]]], members: list[str], total: int) -> int:
    """The manifest's shard entries written as `write_json_atomic` writes them, offsets of `total`'s digits."""
    big = max(total, 1)
    entries = [
        {"name": "train-000000.tar", "index": i, "samples": len(chunk), "bytes": big, "sha256": "0" * 64,
         "keys": [k for k, _ in chunk], "members": [{f"{m}.npy": [big, big] for m in [*members, "meta"]}] * len(chunk)}
        for i, chunk in enumerate(chunks)
    ]
    return len(json.dumps(entries, indent=2, sort_keys=True)) + _MANIFEST_HEADER


def plan_cache(
    segments: dict[str, list[Segment]], settings: CacheSettings, shard_bytes: int, out: Path | str,
    world_size: int = 1, key: Callable[[Segment], str] = lambda seg: seg.key,
) -> CachePlan:
    """The plan of writing `segments` into a cache of `settings` in shards of `shard_bytes`.

    Shards roll as `CacheWriter` rolls them (once their arrays reach the budget), per split and per rank.
    """
    arrays = sample_arrays(settings)
    array_bytes = {field: _npy_bytes(shape, dtype) for field, (shape, dtype) in arrays.items()}
    raw = {field: math.prod(shape) * dtype.itemsize for field, (shape, dtype) in arrays.items()}
    per_shard = max(1, -(-shard_bytes // sum(raw.values())))
    tar = settings.format == "wds"
    chunks = []
    for split_segments in segments.values():
        for rank in range(world_size):
            mine = [(key(seg), seg) for i, seg in enumerate(split_segments) if i % world_size == rank]
            chunks += [mine[start : start + per_shard] for start in range(0, len(mine), per_shard)]
    total = sum(_tar_shard(chunk, array_bytes) if tar else _h5_shard(chunk, raw) for chunk in chunks)
    total += _manifest_bytes(chunks, list(array_bytes) if tar else [], total)
    existing = sum(p.stat().st_size for p in Path(out).rglob("*") if p.is_file()) if Path(out).is_dir() else 0
    return CachePlan(
        out=str(out), segments={split: len(segs) for split, segs in segments.items()},
        frames=sum(len(seg.frames) for segs in segments.values() for seg in segs), shards=len(chunks), bytes=total,
        existing=existing, free=free_bytes(out), feature_dtype=settings.feature_dtype, format=settings.format,
    )


def free_bytes(out: Path | str) -> int | None:
    """Free bytes on the file system `out` is (or will be) on: its nearest existing ancestor's."""
    existing = Path(out).absolute()
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    try:
        return shutil.disk_usage(existing).free
    except OSError:
        return None
