"""Reads `come-cache/1` caches: manifest checks, shard verification and a DDP-aware segment stream.

A cache is a directory or a URL (`s3://`, `gs://`, `http(s)://`, anything fsspec opens; see `remote`).
"""

from __future__ import annotations

import io
import itertools
import json
import os
import random
import tarfile
import warnings
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import h5py
import numpy as np
import torch
from torch.utils.data import IterableDataset, get_worker_info

from come_distill.cache import remote
from come_distill.cache.format import (
    MANIFEST,
    CacheError,
    CorruptShardError,
    confidence_field,
    feature_field,
    parse_manifest,
    read_manifest,
    scale_field,
    sha256_file,
)

__all__ = ["Cache", "ShardFrames", "ShardRecord", "SegmentStream", "dequantize", "read_shard"]


@dataclass(frozen=True)
class ShardRecord:
    """One finished shard as the manifest lists it; `fs` is its `remote.Remote` when the cache is a URL.

    `members` (tar shards of this version) gives per sample `{member suffix: [data offset, size]}`, so a
    remote reader fetches byte ranges; `keys` are the samples' keys in shard order.
    """

    split: str
    path: Path | str
    samples: int
    bytes: int
    sha256: str
    fs: Any = field(default=None, compare=False, repr=False)
    members: list[dict[str, list[int]]] | None = field(default=None, compare=False, repr=False)
    keys: list[str] | None = field(default=None, compare=False, repr=False)

    @property
    def name(self) -> str:
        """The shard's file name."""
        return str(self.path).rstrip("/").rsplit("/", 1)[-1]


class Cache:
    """A cache directory or URL opened for reading: its manifest, shards and the checks a reader needs."""

    def __init__(self, root: Path | str) -> None:
        self.fs: Any = None
        if remote.is_url(root):
            self.root: Path | str = str(root).rstrip("/")
            self.fs = remote.Remote(self.root)
            self._base = self.fs.root
            self.manifest = self._remote_manifest()
        else:
            self.root = Path(str(root).removeprefix("file://"))
            self.manifest = read_manifest(self.root)
        m = self.manifest
        self.layers: list[int] = list(m["layers"])
        self.targets: list[str] = list(m["targets"])
        self.feature_dim: int = int(m["feature_dim"])
        self.grid: tuple[int, int] = tuple(m["grid"])
        self.image_size: tuple[int, int] = tuple(m["image_size"])
        self.segment_length: int = int(m["segment_length"])
        self.format: str = m["format"]
        self.feature_dtype: str = m["feature_dtype"]
        self.backbone: dict[str, Any] = m["backbone"]
        if not m.get("complete", False):
            warnings.warn(
                f"cache {self.root} is incomplete (its build was interrupted or is still running); "
                "only its finished shards are read. Re-run the same come-cache command to finish it.",
                stacklevel=2,
            )

    def _remote_manifest(self) -> dict[str, Any]:
        try:
            text = self.fs.cat(remote.join(self._base, MANIFEST))
        except FileNotFoundError:
            raise CacheError(
                f"{self.root} has no {MANIFEST}: it is not a come-distill cache (check the URL), or its build "
                "has not finished a shard yet"
            ) from None
        return parse_manifest(text.decode(), remote.join(str(self.root), MANIFEST))

    @property
    def splits(self) -> dict[str, int]:
        """Samples per split, for the splits that have any."""
        return {s: self.num_samples(s) for s in self.manifest["splits"] if self.num_samples(s)}

    def shards(self, split: str) -> list[ShardRecord]:
        """Finished shards of `split` in manifest order (empty when the split has none)."""
        content = self.manifest["splits"].get(split, {"shards": []})
        return [
            ShardRecord(
                split, self._location(s["name"]), int(s["samples"]), int(s["bytes"]), s["sha256"], self.fs,
                s.get("members"), s.get("keys"),
            )
            for s in content["shards"]
        ]

    def _location(self, name: str) -> Path | str:
        return remote.join(self._base, name) if self.fs is not None else self.root / name

    def num_samples(self, split: str) -> int:
        """Number of segments in `split`."""
        return sum(s.samples for s in self.shards(split))

    def check_layer(self, layer: int | None) -> int:
        """Resolve the layer to read: `None` means the only cached layer; a missing one lists what is there."""
        if layer is None:
            if len(self.layers) != 1:
                raise CacheError(f"cache {self.root} holds layers {self.layers}; choose one with data.layer")
            return self.layers[0]
        if layer not in self.layers:
            raise CacheError(f"cache {self.root} has no layer {layer}; it holds layers {self.layers}")
        return layer

    def check_target(self, target: str) -> str:
        """A target the cache lacks is an error that lists the ones it has."""
        if target not in self.targets:
            raise CacheError(f"cache {self.root} has no target {target!r}; it holds targets {self.targets}")
        return target

    def trajectory_subset(self, split: str, fraction: float, seed: int = 0) -> frozenset[str] | None:
        """Keys of the segments of a seeded `fraction` of the split's trajectories (None: all of them).

        Whole trajectories are kept or dropped, as the splits are made; with one seed a smaller fraction's
        trajectories are among a larger one's, so a data-scaling curve adds data rather than redrawing it.
        """
        if not 0 < fraction <= 1:
            raise ValueError(f"the fraction of {split} trajectories must be in (0, 1], got {fraction}")
        if fraction == 1:
            return None
        keys = [k for shard in self.check_split(split) for k in (shard.keys or [])]
        if len(keys) != self.num_samples(split):
            raise CacheError(f"cache {self.root} lists no segment keys per shard; rebuild it to train on a subset")
        trajectories = sorted({k.rsplit("/", 1)[0] for k in keys})
        random.Random(seed).shuffle(trajectories)
        kept = set(trajectories[: max(1, round(fraction * len(trajectories)))])
        return frozenset(k for k in keys if k.rsplit("/", 1)[0] in kept)

    def check_split(self, split: str) -> list[ShardRecord]:
        """Shards of a split that must not be empty."""
        shards = self.shards(split)
        if not shards or not any(s.samples for s in shards):
            raise CacheError(
                f"split {split!r} of cache {self.root} has no segments (splits with data: {self.splits}); "
                "rebuild the cache with other split fractions or environments, or pick another split"
            )
        return shards

    @staticmethod
    def verify(shard: ShardRecord) -> None:
        """Raise `CorruptShardError` when the shard's file is missing or its size or sha256 differ.

        A remote shard is streamed whole once for its sha256 (a whole-shard checksum cannot be checked by
        range); a stream checks a shard once per process, so the bytes it moves are those of a local cache.
        """
        if shard.fs is not None:
            found = shard.fs.size_and_sha256(str(shard.path))
            size, digest = found if found is not None else (None, "")
        else:
            size = shard.path.stat().st_size if shard.path.is_file() else None
            digest = sha256_file(shard.path) if size == shard.bytes else ""
        if size is None:
            raise CorruptShardError(f"shard {shard.path} listed in the manifest is missing; rebuild the cache")
        if size != shard.bytes:
            raise CorruptShardError(f"shard {shard.path} has {size} bytes, the manifest says {shard.bytes}")
        if digest != shard.sha256:
            raise CorruptShardError(
                f"shard {shard.path} is corrupt: sha256 {digest[:12]}... differs from the manifest's "
                f"{shard.sha256[:12]}...; delete it and its manifest entry and re-run come-cache, or skip it "
                "with data.skip_corrupt=true"
            )

    def verify_all(self) -> list[tuple[ShardRecord, str]]:
        """Every bad shard of every split with the reason."""
        bad = []
        for split in self.manifest["splits"]:
            for shard in self.shards(split):
                try:
                    self.verify(shard)
                except CorruptShardError as err:
                    bad.append((shard, str(err)))
        return bad


@dataclass(frozen=True)
class ShardFrames:
    """A sample's `[S, ...]` array left in its shard, so that only the frames a batch keeps are read.

    `where` is the byte offset of the array's data in a tar shard, or the row of the HDF5 dataset named
    `field`. A training batch keeps a window of about half the frames: reading only those halves the
    disk traffic, and a shuffle buffer of these costs nothing. With `fs` (a `remote.Remote`) the frames are
    fetched as byte ranges.
    """

    path: Path | str
    fmt: str
    field: str
    where: int
    shape: tuple[int, ...]
    dtype: np.dtype
    fs: Any = None

    def read(self, frames: torch.Tensor | None = None, out: torch.Tensor | None = None) -> torch.Tensor:
        """Frames `frames` (indices into S, any order; all of them by default) as a tensor `[len(frames), ...]`.

        With `out` (contiguous, of that shape and dtype) they are read into it.
        """
        order = list(range(self.shape[0])) if frames is None else [int(f) for f in frames]
        if out is None:
            out = torch.from_numpy(np.empty((len(order), *self.shape[1:]), self.dtype))
        if not order:
            return out
        array = out.numpy()
        if self.fmt == "h5":
            with _h5(self.fs, self.path) as h5:
                for at, first, count in _runs(order):
                    h5[self.field].read_direct(array, np.s_[self.where, first : first + count], np.s_[at : at + count])
            return out
        lo = min(order)
        if sorted(order) == list(range(lo, lo + len(order))):  # a window in any order: one read
            slot = {frame: at for at, frame in enumerate(order)}
            parts = [(lo, [memoryview(array[slot[frame]]).cast("B") for frame in sorted(order)])]
        else:
            parts = [(first, [memoryview(array[at : at + count]).cast("B")]) for at, first, count in _runs(order)]
        frame_bytes = array[0].nbytes
        if self.fs is not None:
            spans = [(self.where + first * frame_bytes, sum(b.nbytes for b in buffers)) for first, buffers in parts]
            fetched = self.fs.ranges(str(self.path), [(a, a + n) for a, n in spans])
            for (_, buffers), data in zip(parts, fetched):
                _scatter(data, buffers)
            return out
        with open(self.path, "rb") as f:
            for first, buffers in parts:
                expected = sum(b.nbytes for b in buffers)
                if os.preadv(f.fileno(), buffers, self.where + first * frame_bytes) != expected:
                    raise CacheError(f"shard {self.path} ends inside the {self.field} array of a sample")
        return out


def _scatter(data: bytes, buffers: list[memoryview]) -> None:
    """Copy consecutive bytes into the buffers in turn."""
    at = 0
    for buffer in buffers:
        buffer[:] = data[at : at + buffer.nbytes]
        at += buffer.nbytes


def _open(fs: Any, path: Path | str) -> Any:
    """A binary file object: the local file, or the remote one through fsspec."""
    return open(path, "rb") if fs is None else fs.open(str(path))


@contextmanager
def _h5(fs: Any, path: Path | str) -> Iterator[h5py.File]:
    """An HDF5 shard opened for reading, local or through fsspec (h5py leaves a file object open: closed here)."""
    if fs is None:
        with h5py.File(path, "r") as h5:
            yield h5
        return
    with fs.open(str(path)) as f, h5py.File(f, "r") as h5:
        yield h5


def _runs(order: list[int]) -> list[tuple[int, int, int]]:
    """`(position, first frame, count)` of each run of consecutive frames in `order`."""
    runs: list[tuple[int, int, int]] = []
    for at, frame in enumerate(order):
        if runs and runs[-1][1] + runs[-1][2] == frame:
            runs[-1] = (runs[-1][0], runs[-1][1], runs[-1][2] + 1)
        else:
            runs.append((at, frame, 1))
    return runs


def _npy_header(f: Any) -> tuple[tuple[int, ...], np.dtype]:
    """Shape and dtype of the `.npy` array at `f`'s position, leaving `f` at its data."""
    version = np.lib.format.read_magic(f)
    read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
    shape, fortran, dtype = read_header(f)
    if fortran:
        raise CacheError(f"{getattr(f, 'name', 'an array')} holds a Fortran-ordered array; come-cache writes C order")
    return tuple(shape), dtype


def _tar_samples(
    path: Path | str, wanted: dict[str, str], lazy: frozenset[str] = frozenset(), fs: Any = None
) -> Iterator[dict[str, Any]]:
    """Samples of a webdataset tar (consecutive members `{key}.{field}.{ext}`) with the `wanted` member suffixes.

    Each wanted `.npy` is read straight from the file into its array (one copy): webdataset's streaming
    reader joins 10 kB blocks, several times slower for arrays of tens of megabytes. Fields in `lazy`
    come back as `ShardFrames`, only their header read.
    """
    sample: dict[str, Any] = {}
    with _open(fs, path) as raw, tarfile.open(fileobj=raw, mode="r:") as tar:
        for member in tar:
            key, suffix = member.name.split(".", 1)
            if sample and sample["__key__"] != key:
                yield sample
                sample = {}
            sample["__key__"] = key
            if suffix in wanted:
                raw.seek(member.offset_data)
                field = wanted[suffix]
                if field in lazy:
                    shape, dtype = _npy_header(raw)
                    sample[field] = ShardFrames(path, "wds", field, raw.tell(), shape, dtype, fs)
                elif suffix.endswith(".npy"):
                    sample[field] = np.load(raw, allow_pickle=False)
                else:
                    sample[field] = raw.read(member.size)
    if sample:
        yield sample


# Bytes fetched from the start of a lazy `.npy` member for its header (numpy pads headers to 64 bytes).
_NPY_HEADER_BYTES = 4096


def _ranged_tar_samples(shard: ShardRecord, wanted: dict[str, str], lazy: frozenset[str]) -> Iterator[dict[str, Any]]:
    """Samples of a remote tar whose member offsets the manifest lists: each sample's wanted members in one fetch."""
    for key, members in zip(shard.keys, shard.members):
        slots = [(suffix, f, *members[suffix]) for suffix, f in wanted.items() if suffix in members]
        ranges = [(at, at + (min(size, _NPY_HEADER_BYTES) if f in lazy else size)) for _, f, at, size in slots]
        sample: dict[str, Any] = {"__key__": key}
        for (suffix, f, at, _), data in zip(slots, shard.fs.ranges(str(shard.path), ranges)):
            buffer = io.BytesIO(data)
            if f in lazy:
                shape, dtype = _npy_header(buffer)
                sample[f] = ShardFrames(shard.path, "wds", f, at + buffer.tell(), shape, dtype, shard.fs)
            elif suffix.endswith(".npy"):
                sample[f] = np.load(buffer, allow_pickle=False)
            else:
                sample[f] = data
        yield sample


def read_shard(
    shard: Path | ShardRecord, fmt: str, fields: tuple[str, ...], lazy: tuple[str, ...] = ()
) -> Iterator[dict[str, Any]]:
    """Samples of one shard (a local path, or a manifest record, local or remote) with the asked fields.

    Arrays, `meta` as a dict, plus `__key__`. Fields also in `lazy` come back as `ShardFrames`, read later
    and only in part. A remote tar shard listed with its member offsets is read as byte ranges of the
    asked members; one of an older cache without offsets is parsed through a remote file object instead
    (each header and member crosses the network).
    """
    fs = shard.fs if isinstance(shard, ShardRecord) else None
    path = shard.path if isinstance(shard, ShardRecord) else shard
    if fmt == "h5":
        with _h5(fs, path) as h5:
            missing = [f for f in fields if f not in h5]
            if missing:
                raise CacheError(f"shard {path} lacks fields {missing}")
            keys = h5["__key__"].asstr()[:]
            for i, key in enumerate(keys):
                sample = {"__key__": key}
                for f in fields:
                    if f in lazy:
                        sample[f] = ShardFrames(path, "h5", f, i, h5[f].shape[1:], h5[f].dtype, fs)
                        continue
                    value = h5[f][i]
                    sample[f] = json.loads(value) if f == "meta" else np.asarray(value)
                yield sample
        return
    names = {f"{f}.json" if f == "meta" else f"{f}.npy": f for f in fields}
    ranged = fs is not None and shard.members is not None and shard.keys is not None
    lazy_set = frozenset(lazy)
    samples = _ranged_tar_samples(shard, names, lazy_set) if ranged else _tar_samples(path, names, lazy_set, fs)
    for sample in samples:
        missing = [name for name, f in names.items() if f not in sample]
        if missing:
            raise CacheError(f"sample {sample['__key__']} in shard {path} lacks field {missing[0]}")
        if "meta" in sample:
            sample["meta"] = json.loads(sample["meta"])
        yield sample


def _rank_and_world() -> tuple[int, int]:
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


class SegmentStream(IterableDataset):
    """Segments of one split as tensors, split across DDP ranks and DataLoader workers without overlap.

    With enough shards every consumer reads whole shards (shuffled per epoch when `shuffle`); otherwise
    every consumer reads all shards and keeps every n-th sample. Each shard is verified against the
    manifest the first time a process opens it; a corrupt one is an error, or skipped with a warning
    when `skip_corrupt`. `repeat` makes the stream endless (training with `max_steps`).
    `skip_batches` fast-forwards past the batches of `batch_size` that a resumed run already used,
    taking the DataLoader's round-robin over workers into account, so a resumed run sees the same data.
    Features of an int8 cache come back as float16 unless `dequantize=False`: then as the stored int8
    with their float16 per-token `scale` [S, h, w, 1], half the bytes to move (see `dequantize`).
    `lazy_features` leaves the features in the shard as `ShardFrames`, for a collate that reads only
    the frames it keeps (it needs `dequantize=False` for an int8 cache). `keep` limits the stream to
    those segment keys (`Cache.trajectory_subset`); shards without any are not opened.
    """

    def __init__(
        self,
        cache: Cache,
        split: str,
        layer: int,
        target: str,
        shuffle: bool = False,
        repeat: bool = False,
        shuffle_buffer: int = 64,
        seed: int = 0,
        with_thumbs: bool = False,
        verify: bool = True,
        skip_corrupt: bool = False,
        skip_batches: int = 0,
        batch_size: int = 1,
        dequantize: bool = True,
        lazy_features: bool = False,
        keep: frozenset[str] | None = None,
    ) -> None:
        if lazy_features and dequantize and cache.feature_dtype == "int8":
            raise ValueError("lazy_features of an int8 cache need dequantize=False (dequantise after the read)")
        self.cache, self.split = cache, split
        self.dequantize, self.lazy_features = dequantize, lazy_features
        self.skip_batches, self.batch_size = skip_batches, batch_size
        self.shards = cache.check_split(split)
        self.keep = keep
        if keep is not None:
            self.shards = [s for s in self.shards if s.keys is None or not keep.isdisjoint(s.keys)]
        self.layer, self.target = cache.check_layer(layer), cache.check_target(target)
        self.shuffle, self.repeat, self.shuffle_buffer, self.seed = shuffle, repeat, shuffle_buffer, seed
        scales = (scale_field(self.layer),) if cache.feature_dtype == "int8" else ()
        thumbs = ("thumb",) if with_thumbs else ()
        self.fields = (feature_field(self.layer), *scales, confidence_field(self.target), "meta", *thumbs)
        self.verify, self.skip_corrupt = verify, skip_corrupt
        self.epoch = 0
        self._verified: set[Path | str] = set()

    def set_epoch(self, epoch: int) -> None:
        """Reshuffle shards and samples differently in each epoch (Lightning calls this)."""
        self.epoch = epoch

    def _consumer(self) -> tuple[int, int]:
        rank, world = _rank_and_world()
        info = get_worker_info()
        worker, workers = (info.id, info.num_workers) if info else (0, 1)
        return rank * workers + worker, world * workers

    def _check(self, shard: ShardRecord) -> bool:
        if not self.verify or shard.path in self._verified:
            return True
        try:
            Cache.verify(shard)
        except CorruptShardError as err:
            if not self.skip_corrupt:
                raise
            warnings.warn(f"skipping corrupt shard: {err}", stacklevel=2)
            return False
        self._verified.add(shard.path)
        return True

    def _samples(self, epoch: int) -> Iterator[dict[str, Any]]:
        consumer, consumers = self._consumer()
        shards = list(self.shards)
        if self.shuffle:
            random.Random(self.seed * 100003 + epoch).shuffle(shards)
        whole_shards = len(shards) >= consumers
        if whole_shards:
            shards = shards[consumer::consumers]
        index = 0
        for shard in shards:
            if not self._check(shard):
                continue
            lazy = (feature_field(self.layer),) if self.lazy_features else ()
            for sample in read_shard(shard, self.cache.format, self.fields, lazy):
                if self.keep is not None and sample["__key__"] not in self.keep:
                    continue
                index += 1
                if whole_shards or (index - 1) % consumers == consumer:
                    yield sample

    def _to_tensors(self, sample: dict[str, Any]) -> dict[str, Any]:
        target = sample[confidence_field(self.target)]
        if not np.isfinite(target).all():
            raise CacheError(
                f"segment {sample['__key__']} of cache {self.cache.root} has non-finite {self.target} "
                "confidence; rebuild the cache (come-cache skips such segments)"
            )
        features = sample[feature_field(self.layer)]
        if not isinstance(features, ShardFrames):
            features = torch.from_numpy(features)
        item = {"key": sample["__key__"], "features": features, "target": torch.from_numpy(target)}
        if self.cache.feature_dtype == "int8":
            item["scale"] = torch.from_numpy(sample[scale_field(self.layer)])
            if self.dequantize:
                item = dequantize(item)
        if "thumb" in sample:
            item["thumb"] = torch.from_numpy(sample["thumb"])
        return item

    def _samples_to_skip(self) -> int:
        info = get_worker_info()
        worker, workers = (info.id, info.num_workers) if info else (0, 1)
        return len(range(worker, self.skip_batches, workers)) * self.batch_size

    def _raw_stream(self) -> Iterator[dict[str, Any]]:
        epoch = self.epoch
        while True:
            stream = self._samples(epoch)
            if self.shuffle:
                rng = random.Random(self.seed * 7919 + epoch * 31 + self._consumer()[0])
                stream = _buffered_shuffle(stream, self.shuffle_buffer, rng)
            yield from stream
            if not self.repeat:
                return
            epoch += 1

    def __iter__(self) -> Iterator[dict[str, Any]]:
        for sample in itertools.islice(self._raw_stream(), self._samples_to_skip(), None):
            yield self._to_tensors(sample)


def dequantize(batch: dict[str, Any]) -> dict[str, Any]:
    """int8 `features` times their per-token `scale`, as float16; for a sample or a batch on any device.

    Anything without a `scale` (a float16 or float32 cache) is returned as it is.
    """
    if "scale" not in batch:
        return batch
    batch = dict(batch)
    scale = batch.pop("scale")
    batch["features"] = batch["features"].to(torch.float16).mul_(scale)
    return batch


def _buffered_shuffle(stream: Iterator[Any], size: int, rng: random.Random) -> Iterator[Any]:
    """Shuffle a stream through a buffer of `size` items (webdataset's strategy, seeded)."""
    buffer: list[Any] = []
    for item in stream:
        buffer.append(item)
        if len(buffer) >= size:
            yield buffer.pop(rng.randrange(len(buffer)))
    rng.shuffle(buffer)
    yield from buffer
