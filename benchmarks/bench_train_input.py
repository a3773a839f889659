"""Figure 3: training reads its shards about as fast as it would train on tensors already in memory.

One training step = the predictor's forward (bf16 autocast on CUDA), the ranking loss, backward and
AdamW. Measured: steps/s with batches from one `CacheDataModule.train_dataloader()` (persistent
DataLoader workers over `SegmentStream`: shuffled, endless, each shard verified when first opened,
the augmentation's windows and frame orders applied as the workers stack the batch), against the same
steps on the same batches held on the device (each round replays the batches the shard round trained on).
Caches are written with the real `CacheWriter`; a first round, untimed, starts the workers.
"""

from __future__ import annotations

import shutil
import statistics
import sys
import tempfile
import time
from collections.abc import Iterator
from functools import partial
from pathlib import Path
from typing import Any

import torch
from common import Result, interleaved, main, paired_ratio, sync, write_learnable_cache

from come_distill.training.batch_ring import RingCacheDataModule
from come_distill.training.datamodule import CacheDataModule
from come_distill.training.module import DistillModule

TARGET = 0.90
# (shard format, feature dtype, through the batch ring: RingCacheDataModule) of each row
VARIANTS = (("wds", "float16", False), ("h5", "float16", False), ("wds", "int8", False), ("wds", "float16", True))


def to_device(batch: dict[str, Any], device: torch.device, data: CacheDataModule) -> dict[str, Any]:
    """What Lightning does with a batch before the step: the transfer, then the DataModule's hook (int8 -> float16).

    On a CPU a batch ring's tensors stay views of its slots, which later batches overwrite: a replay
    then trains on other values of the same shapes, which costs the same time.
    """
    moved = {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
    return data.on_after_batch_transfer(moved, 0)


def loader_alone(stream: Iterator[dict[str, Any]], steps: int, device: torch.device) -> float:
    """Bytes/s the loader hands over with no training: to the GPU, or on a CPU copied once, as the pin thread would."""
    staging = torch.empty(0, dtype=torch.uint8)
    total = 0
    sync(device)
    start = time.perf_counter()
    for _ in range(steps):
        batch_ = next(stream)
        for value in batch_.values():
            if isinstance(value, torch.Tensor):
                total += value.nbytes
                if device.type == "cuda":
                    value.to(device, non_blocking=True)
                else:
                    flat = value.reshape(-1).view(torch.uint8)
                    staging = staging if staging.numel() >= flat.numel() else torch.empty(flat.numel(), dtype=torch.uint8)
                    staging[: flat.numel()].copy_(flat)
    sync(device)
    return total / (time.perf_counter() - start)


def run(quick: bool, device: torch.device, variants: tuple[tuple[str, str, bool], ...] = VARIANTS) -> list[Result]:
    # else: configs/vggt.yaml's batches, 8 segments of 32 frames of 37x37 VGGT-1B layer-15 features (720 MB).
    dim, grid, length, batch, workers, steps, rounds, segments, shard_bytes = (
        (1024, (12, 12), 8, 2, 1, 8, 7, 40, 8 << 20) if quick else (1024, (37, 37), 32, 8, 4, 16, 5, 48, 256 << 20)
    )
    module = DistillModule(in_dim=dim).to(device)
    optimizer = torch.optim.AdamW(module.parameters(), lr=1e-4)
    autocast = torch.autocast(device.type, torch.bfloat16, enabled=device.type == "cuda")

    def train_step(batch_: dict[str, Any]) -> None:
        with autocast:
            scores = module(batch_["features"])
        loss = module.loss_fn(scores.float(), batch_["target"].float())
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    def from_shards(
        stream: Iterator[dict[str, Any]], seen: list[dict[str, Any]], moved: list[int], data: CacheDataModule
    ) -> None:
        for _ in range(steps):
            batch_ = next(stream)
            moved.append(sum(v.nbytes for v in batch_.values() if isinstance(v, torch.Tensor)))
            seen.append(to_device(batch_, device, data))
            train_step(seen[-1])

    def from_memory(seen: list[dict[str, Any]]) -> None:
        for batch_ in seen:
            train_step(batch_)

    results = []
    for fmt, dtype, ring in variants:
        work = Path(tempfile.mkdtemp(prefix=f"bench-train-{fmt}-"))
        root = write_learnable_cache(
            work, fmt, {"train": segments}, dim, grid, length, feature_dtype=dtype, shard_bytes=shard_bytes
        )
        data = (RingCacheDataModule if ring else CacheDataModule)(str(root), batch_size=batch, num_workers=workers)
        stream = iter(data.train_dataloader())
        times: dict[str, list[float]] = {"shards": [], "memory": []}
        moved: list[int] = []  # bytes of each timed batch as the workers hand it over
        for index in range(1 + rounds):
            seen: list[dict[str, Any]] = []  # the shard round's batches, which the memory round replays
            sizes: list[int] = []
            variants = {"shards": partial(from_shards, stream, seen, sizes, data), "memory": partial(from_memory, seen)}
            for name, part in interleaved(variants, rounds=1, device=device, warmup=0).items():
                if index:  # the first round starts the workers
                    times[name] += part
            moved += sizes if index else []
        alone = loader_alone(stream, steps, device)
        del stream, seen
        shutil.rmtree(work)
        ratio = paired_ratio(times["memory"], times["shards"])  # steps/s from shards / steps/s from memory
        step_bytes = statistics.mean(moved)
        delivered, needed = sum(moved) / sum(times["shards"]), step_bytes * steps / statistics.median(times["memory"])
        results.append(
            Result(
                f"3. training steps/s from {fmt} shards{' (int8 features)' if dtype == 'int8' else ''}"
                f"{' through RingCacheDataModule' if ring else ''} / from memory",
                f"{ratio:.3f}",
                f">= {TARGET:.2f}",
                ratio >= TARGET,
                f"batches of {batch} segments of {length} frames (random windows) x {grid[0]}x{grid[1]} x C={dim} "
                f"{dtype}, {workers} worker(s), "
                f"{segments} segments, {rounds} rounds of {steps} steps; "
                f"{steps / statistics.median(times['memory']):.2f} steps/s from memory; {step_bytes / 1e6:.1f} MB a step "
                f"handed over by the workers: {delivered / 1e9:.2f} GB/s from shards, {needed / 1e9:.2f} GB/s to keep up, "
                f"{alone / 1e9:.2f} GB/s from the loader alone",
            )
        )
    return results


if __name__ == "__main__":
    main(run, __doc__.splitlines()[0], sys.argv[1:])
