"""LightningDataModule over a feature cache: split, layer and target selection, augmentation, batching."""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import lightning as L
import torch
from torch.utils.data import DataLoader, default_collate

from .cache_reader import Cache, SegmentStream, ShardFrames, dequantize

__all__ = ["CacheDataModule", "SegmentAugment", "batch_seed", "collate"]


def collate(items: list[dict[str, Any]], augment: SegmentAugment | None = None) -> dict[str, Any]:
    """Stack segments into a batch: features [B,S,h,w,C], target [B,S,h,w], thumb [B,S,h',w',3], int8 scale [B,S,h,w,1].

    With `augment`, only the frames it keeps are stacked, so a random window of a segment costs its
    own bytes and not the whole segment's through the pinned copy and the host-to-device transfer;
    features still in their shard (`ShardFrames`) are read for those frames only.
    `default_collate` stacks straight into shared memory in a DataLoader worker, saving the copy that
    sending an ordinary tensor to the main process makes.
    """
    keys = [it["key"] for it in items]
    frames = augment.frames(keys, len(items[0]["target"])) if augment is not None else None
    batch: dict[str, Any] = {"key": keys}
    rows = list(frames) if frames is not None else [None] * len(items)
    for name in ("features", "scale", "target", "thumb"):
        if name in items[0]:
            values = [
                value.read(index) if isinstance(value, ShardFrames) else value if index is None else value[index]
                for value, index in zip((it[name] for it in items), rows, strict=True)
            ]
            batch[name] = default_collate(values)
    return batch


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
        cache_dir: the cache directory (its manifest.json is read at once).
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
    ) -> None:
        super().__init__()
        if batch_size < 1:
            raise ValueError(f"data.batch_size must be at least 1, got {batch_size}")
        if min_frames < 1:
            raise ValueError(f"data.min_frames must be at least 1, got {min_frames}")
        # The resolved layer is logged with the model's hyper-parameters (linked by come-train).
        self.save_hyperparameters(ignore=["layer"])
        self.cache = Cache(Path(cache_dir))
        self.layer = self.cache.check_layer(layer)
        self.target = self.cache.check_target(target)
        self.augment = SegmentAugment(crop_segment, permute_segment, min_frames, seed)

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
            lazy_features=train,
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

    def on_after_batch_transfer(self, batch: dict[str, Any], dataloader_idx: int) -> dict[str, Any]:
        """int8 features travel as they are stored and become float16 on the device."""
        return dequantize(batch)

    def train_dataloader(self) -> DataLoader:
        return self._loader("train", train=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader("val", train=False)

    def test_dataloader(self) -> DataLoader:
        return self._loader("test", train=False)

    def predict_dataloader(self) -> DataLoader:
        return self._loader(self.hparams.predict_split, train=False)
