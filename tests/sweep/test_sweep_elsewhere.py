"""`come-sweep evaluate` from another working folder than the sweep ran in: sweep.json and result.json record
paths relative to that folder, and the sweep is read under the folder given instead."""

from __future__ import annotations

import contextlib
import csv
import io

from come_distill.sweep.cli import main

from synthetic_cache import make_cache
from test_sweep_remote_cache import STEPS


def test_a_sweep_run_with_a_relative_out_is_evaluated_from_elsewhere(tmp_path, monkeypatch):
    cache = make_cache(tmp_path / "c", layers=(4,), counts={"train": 8, "val": 4, "test": 4})
    (tmp_path / "here").mkdir()
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "here")
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        assert main(["--grid", "model.loss=ranking", "--out", "sweeps/s", "--jobs", "1", "--data.cache_dir", str(cache),
                     "--data.layer", "4", *STEPS]) == 0
        monkeypatch.chdir(tmp_path / "elsewhere")
        code = main(["evaluate", "--sweep", str(tmp_path / "here" / "sweeps" / "s"), "--group", "2x2"])
    assert code == 0, stdout.getvalue()
    with (tmp_path / "here" / "sweeps" / "s" / "results.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert {r["group"] for r in rows} == {"3x3", "2x2"} and {r["status"] for r in rows} == {"finished"}
    run = tmp_path / "here" / "sweeps" / "s" / "runs" / "model.loss=ranking,seed=0"
    assert all(r["best_checkpoint"].startswith(f"{run}/lightning_logs/") for r in rows)
    assert not (tmp_path / "elsewhere" / "sweeps").exists()
