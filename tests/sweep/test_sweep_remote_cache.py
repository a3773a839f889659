"""`come-sweep` on a cache behind a URL: the run's cache is recorded as the URL, not as a local path made of it."""

from __future__ import annotations

import contextlib
import csv
import io

from come_distill.sweep.cli import main

from served import serve
from synthetic_cache import make_cache

STEPS = [
    "--trainer.max_steps", "4", "--trainer.val_check_interval", "2", "--trainer.check_val_every_n_epoch", "null",
    "--trainer.log_every_n_steps", "2", "--trainer.accelerator", "cpu", "--trainer.enable_model_summary", "false",
    "--model.latent_dim", "16", "--model.num_pairs", "1024", "--data.num_workers", "0", "--data.batch_size", "4",
]


def test_a_sweep_trains_and_scores_on_a_served_cache(tmp_path):
    cache = make_cache(tmp_path / "c", layers=(4,), counts={"train": 8, "val": 4, "test": 4})
    out = tmp_path / "s"
    with serve(cache) as (url, _):
        stdout = io.StringIO()
        with contextlib.redirect_stdout(stdout):
            code = main(["--grid", "model.loss=ranking", "--out", str(out), "--jobs", "1",
                         "--data.cache_dir", url, "--data.layer", "4", *STEPS])
            again = main(["evaluate", "--sweep", str(out)])
    assert code == 0 and again == 0, stdout.getvalue()
    assert f"cache {url} (backbone synthetic, cached layers [4])" in stdout.getvalue()
    with (out / "results.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [r["status"] for r in rows] == ["finished"] and float(rows[0]["iou_p50"]) > 0
