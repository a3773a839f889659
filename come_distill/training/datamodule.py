"""LightningDataModule over a feature cache: split, layer and target selection, augmentation, batching."""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass
from functools import partial
from typing import Any

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, default_collate

from come_distill.training.batch_ring import BatchRing, RingLoader
from come_distill.cache.reader import Cache, SegmentStream, ShardFrames, dequantize

__all__ = ["CacheDataModule", "SegmentAugment", "batch_seed", "collate"]


BATCH_FIELDS = ("features", "scale", "target", "thumb")  # what a batch stacks, where its items have them


def collate(
    items: list[dict[str, Any]], augment: SegmentAugment | None = None, ring: BatchRing | None = None
) -> dict[str, Any]:
    """Stack segments into a batch: features [B,S,h,w,C], target [B,S,h,w], thumb [B,S,h',w',3], int8 scale [B,S,h,w,1].

    With `augment`, only the frames it keeps are stacked, so a random window of a segment costs its
    own bytes and not the whole segment's through the pinned copy and the host-to-device transfer;
    features still in their shard (`ShardFrames`) are read for those frames only.
    `default_collate` stacks straight into shared memory in a DataLoader worker, saving the copy that
    sending an ordinary tensor to the main process makes. With `ring` the batch is written into a free
    slot of it instead, and what is returned is the ticket `RingLoader` turns back into the batch.
    """
    keys = [it["key"] for it in items]
    frames = augment.frames(keys, len(items[0]["target"])) if augment is not None else None
    rows = list(frames) if frames is not None else [None] * len(items)
    if ring is not None:
        return _collate_into(ring, items, keys, rows)
    batch: dict[str, Any] = {"key": keys}
    for name in BATCH_FIELDS:
        if name in items[0]:
            values = [
                value.read(index) if isinstance(value, ShardFrames) else value if index is None else value[index]
                for value, index in zip((it[name] for it in items), rows, strict=True)
            ]
            batch[name] = default_collate(values)
    return batch


def _collate_into(
    ring: BatchRing, items: list[dict[str, Any]], keys: list[str], rows: list[torch.Tensor | None]
) -> dict[str, Any]:
    """`collate` into a slot of `ring`: each segment's kept frames read or copied straight to their place."""
    first, shapes = items[0], {}
    for name in BATCH_FIELDS:
        if name in first:
            value = first[name]
            frames = value.shape[0] if rows[0] is None else len(rows[0])
            dtype = torch.from_numpy(np.empty(0, value.dtype)).dtype if isinstance(value, ShardFrames) else value.dtype
            shapes[name] = ((len(items), frames, *value.shape[1:]), dtype)
    slot, out = ring.acquire(shapes)
    for i, (item, index) in enumerate(zip(items, rows, strict=True)):
        for name in shapes:
            value = item[name]
            if isinstance(value, ShardFrames):
                value.read(index, out=out[name][i])
            else:
                out[name][i].copy_(value if index is None else value[index])
    return {"key": keys, "__slot__": slot, "__shapes__": shapes}


def batch_seed(keys: list[str], salt: int) -> int:
    """A seed fixed by the batch's segment keys and `salt`: the same batch gets the same draws on resume."""
    return zlib.crc32("\n".join(keys).encode(), salt & 0xFFFFFFFF)


@dataclass
class SegmentAugment:
    """The reference training augmentation: which frames of each segment of a batch are kept, in which order.

    `crop`: keep a random contiguous window of `min_frames`..S frames (one length for the batch, so it
    stacks); `permute`: shuffle the frame order of each segment independently. Draws come from a
    generator seeded by the batch's keys, so they do not depend on workers, devices or restarts.
    """

    crop: bool = True
    permute: bool = True
    min_frames: int = 2
    seed: int = 0

    def frames(self, keys: list[str], length: int) -> torch.Tensor:
        """Frame indices [B, S'] each of the batch's segments of `length` frames keeps, in their new order."""
        gen = torch.Generator().manual_seed(batch_seed(keys, self.seed))
        start = 0
        if self.crop and length > self.min_frames:
            window = int(torch.randint(self.min_frames, length + 1, (), generator=gen))
            start = int(torch.randint(0, length - window + 1, (), generator=gen))
            length = window
        if self.permute and length > 1:
            return start + torch.argsort(torch.rand(len(keys), length, generator=gen), dim=1)
        return torch.arange(start, start + length).expand(len(keys), length)


class CacheDataModule(L.LightningDataModule):
    """Reads a `come-cache/1` directory for training (train split), validation, test and predict.

    Args:
        cache_dir: the cache directory, or its URL (s3://, gs://, http(s)://: see data/remote.py); its manifest.json
            is read at once.
        layer: encoder layer to train on; None takes the only cached layer.
        target: confidence target (`depth`, `point` or `min`), as cached.
        batch_size: segments per step (per process; use trainer.accumulate_grad_batches for more).
        num_workers: DataLoader worker processes reading shards.
        crop_segment / permute_segment / min_frames: the training augmentation (see SegmentAugment).
        shuffle_buffer: samples held for shuffling in the training stream.
        seed: seed of the shard and sample order and of the augmentation's draws.
        verify: check each shard's sha256 against the manifest when it is first opened.
        skip_corrupt: skip a corrupt shard with a warning instead of stopping.
        predict_split: the split `predict` runs on.
        batch_ring: training batches go through a ring of reusable shared buffers, page-locked once on a
            GPU, that the workers read the kept frames straight into (see `batch_ring`): no fresh shared
            memory and no pinning copy per batch, for VGGT-1B-sized batches. Its slots take about
            4 batches of memory a worker, at the full segment length.
        train_fraction: train on this fraction of the training trajectories (whole ones, drawn with
            `seed`; see `Cache.trajectory_subset`), for data-scaling ablations; validation is untouched.
    """

    def __init__(
        self,
        cache_dir: str,
        layer: int | None = None,
        target: str = "depth",
        batch_size: int = 8,
        num_workers: int = 2,
        crop_segment: bool = True,
        permute_segment: bool = True,
        min_frames: int = 2,
        shuffle_buffer: int = 64,
        seed: int = 0,
        verify: bool = True,
        skip_corrupt: bool = False,
        predict_split: str = "test",
        batch_ring: bool = False,
        train_fraction: float = 1.0,
    ) -> None:
        super().__init__()
        if batch_size < 1:
            raise ValueError(f"data.batch_size must be at least 1, got {batch_size}")
        if min_frames < 1:
            raise ValueError(f"data.min_frames must be at least 1, got {min_frames}")
        # The resolved layer is logged with the model's hyper-parameters (linked by come-train).
        self.save_hyperparameters(ignore=["layer"])
        self.cache = Cache(cache_dir)
        self.layer = self.cache.check_layer(layer)
        self.target = self.cache.check_target(target)
        self.augment = SegmentAugment(crop_segment, permute_segment, min_frames, seed)
        self._train_keys = self.cache.trajectory_subset("train", train_fraction, seed)
        self._ring_loader: RingLoader | None = None

    # Values the CLI links into the model (what it was trained on travels with its checkpoint).
    @property
    def feature_dim(self) -> int:
        return self.cache.feature_dim

    @property
    def image_size(self) -> list[int]:
        return list(self.cache.image_size)

    @property
    def segment_length(self) -> int:
        return self.cache.segment_length

    @property
    def backbone(self) -> str:
        return str(self.cache.backbone.get("name", "unknown"))

    def _consumed_batches(self) -> int:
        """Training batches a resumed run has already used (checkpoints fall on optimiser steps)."""
        trainer = self.trainer
        return trainer.global_step * trainer.accumulate_grad_batches if trainer is not None else 0

    def _stream(self, split: str, train: bool) -> SegmentStream:
        hp = self.hparams
        return SegmentStream(
            self.cache, split, self.layer, self.target, shuffle=train, repeat=train,
            shuffle_buffer=hp.shuffle_buffer, seed=hp.seed, with_thumbs=not train,
            verify=hp.verify, skip_corrupt=hp.skip_corrupt,
            skip_batches=self._consumed_batches() if train else 0, batch_size=hp.batch_size, dequantize=False,
            lazy_features=train, keep=self._train_keys if train else None,
        )

    def _loader(self, split: str, train: bool) -> DataLoader:
        """Training batches are augmented in the workers, as they are stacked."""
        hp = self.hparams
        workers = hp.num_workers
        return DataLoader(
            self._stream(split, train), batch_size=hp.batch_size, num_workers=workers,
            collate_fn=partial(collate, augment=self.augment if train else None),
            persistent_workers=train and workers > 0, pin_memory=torch.cuda.is_available(),
        )

    def _ring_train_loader(self) -> RingLoader:
        """The training loader over a `BatchRing` sized for the largest batch (the whole segment kept)."""
        hp, cache = self.hparams, self.cache
        tokens = hp.batch_size * cache.segment_length * math.prod(cache.grid)
        scale = 2 if cache.feature_dtype == "int8" else 0  # float16 per-token scales
        per_token = cache.feature_dim * np.dtype(cache.feature_dtype).itemsize + 4 + scale  # + float32 target
        workers, hold, prefetch = hp.num_workers, 2, 2  # RingLoader's hold; the DataLoader's prefetch_factor
        per_worker = (prefetch if workers else 0) + -(-hold // max(workers, 1)) + 1
        if self._ring_loader is not None:  # reloaded: the previous ring's pages need not stay locked
            self._ring_loader.ring.unregister()
        ring = BatchRing(workers, per_worker, nbytes=tokens * per_token + 3 * 4096)
        if self.trainer is not None and self.trainer.strategy.root_device.type == "cuda":
            ring.register()
        # Fresh workers each pass: they must not outlive it while its slots are handed out again. They are
        # forked, which is how they get the slots.
        loader = DataLoader(
            self._stream("train", True), batch_size=hp.batch_size, num_workers=hp.num_workers,
            collate_fn=partial(collate, augment=self.augment, ring=ring),
            multiprocessing_context="fork" if hp.num_workers else None,
        )
        self._ring_loader = RingLoader(loader, ring, hold)
        return self._ring_loader

    def on_after_batch_transfer(self, batch: dict[str, Any], dataloader_idx: int) -> dict[str, Any]:
        """int8 features travel as they are stored and become float16 on the device; ring slots are marked copied."""
        if self._ring_loader is not None:
            self._ring_loader.mark_transferred(batch)
        return dequantize(batch)

    def teardown(self, stage: str) -> None:
        if self._ring_loader is not None:
            self._ring_loader.ring.unregister()

    def train_dataloader(self) -> DataLoader | RingLoader:
        return self._ring_train_loader() if self.hparams.batch_ring else self._loader("train", train=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader("val", train=False)

    def test_dataloader(self) -> DataLoader:
        return self._loader("test", train=False)

    def predict_dataloader(self) -> DataLoader:
        return self._loader(self.hparams.predict_split, train=False)
