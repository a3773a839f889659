"""`come-train fit` under real DDP: two CPU processes (gloo) read disjoint segments, train to the weights of one
process with the same global batch, and checkpoint and resume."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from lightning.pytorch.callbacks import Callback

from come_distill.cache.reader import Cache

from synthetic_cache import make_cache

HERE = Path(__file__).resolve().parent  # the subprocess imports this module by class path, and the helpers above

PER_RANK, STEPS = 2, 4
# The weights can be compared exactly only where the arithmetic is the same in both runs, so these settings
# remove every source of difference other than the split of the batch across processes:
# - the z-normalised MSE loss is a mean of per-segment means, so the mean of two ranks' gradients over 2
#   segments each is the gradient over the 4 (the default ranking loss draws random pairs per process);
# - no crop or permutation (the augmentation draws one window per batch), a shuffle buffer of 1, no workers;
# - shards of PER_RANK segments: rank r reads shards r, r+2, ..., so DDP step k sees shards 2k and 2k+1,
#   the very segments of the one-process step k with a batch of 2 * PER_RANK.
ARGS = [
    "--data.num_workers", "0", "--data.shuffle_buffer", "1", "--data.crop_segment", "false",
    "--data.permute_segment", "false", "--model.latent_dim", "16", "--model.loss", "mse",
    "--trainer.accelerator", "cpu", "--trainer.enable_progress_bar", "false", "--trainer.enable_model_summary", "false",
    "--trainer.max_steps", str(STEPS), "--trainer.limit_val_batches", "0", "--trainer.logger", "false",
    "--checkpoint.monitor", "null", "--checkpoint.every_n_train_steps", "2", "--checkpoint.save_top_k", "-1",
    "--checkpoint.filename", "step{step}",
]


class KeyLog(Callback):
    """Appends the segment keys of every training batch to `{folder}/rank{global rank}.jsonl`."""

    def __init__(self, folder: str) -> None:
        self.folder = Path(folder)

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        with open(self.folder / f"rank{trainer.global_rank}.jsonl", "a") as f:
            f.write(json.dumps({"step": trainer.global_step, "keys": list(batch["key"])}) + "\n")


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    root = make_cache(tmp_path_factory.mktemp("ddp") / "c", counts={"train": 16, "val": 2}, shard_bytes=60_000)
    assert {s.samples for s in Cache(root).shards("train")} == {PER_RANK}
    return root


def come_train(cache: Path, root: Path, *extra: str) -> Path:
    """`come-train fit` in a fresh process (DDP starts its second rank by running the same command again)."""
    root.mkdir(parents=True, exist_ok=True)
    callbacks = json.dumps([{"class_path": "test_ddp.KeyLog", "init_args": {"folder": str(root)}}])
    command = [shutil.which("come-train") or f"{sys.executable} -m come_distill.training.cli", "fit",
               "--data.cache_dir", str(cache), *ARGS, "--trainer.default_root_dir", str(root),
               "--trainer.callbacks", callbacks, *extra]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(HERE), str(HERE.parent), os.environ.get("PYTHONPATH", "")]),
           "OMP_NUM_THREADS": "1"}
    done = subprocess.run(command, env=env, cwd=root, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-4000:]
    return root


def weights(root: Path, step: int) -> dict[str, torch.Tensor]:
    state = torch.load(root / "checkpoints" / f"step{step}.ckpt", map_location="cpu", weights_only=False)
    return {k: v for k, v in state["state_dict"].items() if k.startswith("predictor.")}


def seen(root: Path) -> dict[int, list[dict]]:
    return {int(p.stem[4:]): [json.loads(line) for line in p.read_text().splitlines()]
            for p in root.glob("rank*.jsonl")}


DDP = ["--trainer.strategy", "ddp", "--trainer.devices", "2", "--data.batch_size", str(PER_RANK)]


@pytest.fixture(scope="module")
def ddp_run(cache, tmp_path_factory, ddp_lock):
    return come_train(cache, tmp_path_factory.mktemp("ddp_run"), *DDP)


def test_ranks_see_disjoint_segments(cache, ddp_run):
    by_rank = seen(ddp_run)
    assert sorted(by_rank) == [0, 1]
    keys = {rank: [k for batch in batches for k in batch["keys"]] for rank, batches in by_rank.items()}
    assert all(len(batches) == STEPS for batches in by_rank.values())
    assert not set(keys[0]) & set(keys[1])
    assert len(set(keys[0]) | set(keys[1])) == 2 * PER_RANK * STEPS == Cache(cache).num_samples("train")


def test_ddp_ends_with_the_weights_of_one_process_with_the_same_global_batch(cache, ddp_run, tmp_path):
    single = come_train(cache, tmp_path, "--trainer.devices", "1", "--data.batch_size", str(2 * PER_RANK))
    ddp_keys = seen(ddp_run)
    for step, batch in enumerate(seen(single)[0]):
        assert sorted(batch["keys"]) == sorted(ddp_keys[0][step]["keys"] + ddp_keys[1][step]["keys"])
    a, b = weights(ddp_run, STEPS), weights(single, STEPS)
    assert a.keys() == b.keys()
    # Two biases have a zero gradient in exact arithmetic: the loss standardises the scores (blind to the last
    # bias) and softmax is blind to the key bias. Their computed gradients are rounding noise, which Adam
    # scales up to whole steps, so they differ between any two summation orders; they are compared loosely.
    blind = {"predictor.proj2.2.bias": slice(None), "predictor.block.attn.qkv.bias": slice(16, 32)}
    for key in a:  # the same sums in another order: equal to float32 rounding
        x, y = a[key].clone(), b[key].clone()
        if key in blind:
            torch.testing.assert_close(x[blind[key]], y[blind[key]], rtol=0, atol=STEPS * 1e-3)  # lr per step
            x[blind[key]] = y[blind[key]] = 0
        torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-6)
    moved = weights(ddp_run, 2)
    assert any(not torch.equal(moved[k], a[k]) for k in a)  # training did change them between the checkpoints


def test_a_ddp_run_resumes_from_its_checkpoint_to_the_same_weights(cache, ddp_run, tmp_path, ddp_lock):
    middle = ddp_run / "checkpoints" / "step2.ckpt"
    resumed = come_train(cache, tmp_path, *DDP, "--ckpt_path", str(middle))
    assert all(batches[0]["step"] == 2 and len(batches) == STEPS - 2 for batches in seen(resumed).values())
    a, b = weights(resumed, STEPS), weights(ddp_run, STEPS)
    for key in a:  # the same processes and order as the uninterrupted run: exactly its weights
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)
    for rank in (0, 1):  # a resumed rank reads on from where it stopped
        assert [x["keys"] for x in seen(resumed)[rank]] == [x["keys"] for x in seen(ddp_run)[rank][2:]]
