"""`come-sweep --downstream` on finished runs of a real cache: the merged depth error joins the table and figure."""

from __future__ import annotations

import csv
import json
import math
import shutil
from pathlib import Path

import pytest
import torch

from come_distill.accelerate.scorers import TINY_PREDICTOR as PREDICTOR
from come_distill.cache.builder import BuildConfig, build_cache
from come_distill.demo.synthetic import generate_dataset
from come_distill.predictor import ConfidencePredictor
from come_distill.predictor.io import save_safetensors
from come_distill.sweep import cli, downstream
from come_distill.sweep.grid import Run
from come_distill.sweep.runner import LOG, Outcome
from come_distill.sweep.scoring import evaluate_checkpoint


@pytest.fixture(scope="module")
def sweep(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[Outcome], list]:
    """Two finished runs (the shipped predictor and an untrained one) reported with --downstream."""
    root = tmp_path_factory.mktemp("sweep")
    generate_dataset(root / "data", envs=("swA", "swB", "swC"), trajectories_per_env=1, frames=2, size=(224, 299),
                     seed=4)
    cache = root / "cache"
    build_cache(BuildConfig(data=root / "data", out=cache, model="vggt-tiny-synthetic", layers=(4,), segment_length=2,
                            workers=0))
    torch.manual_seed(0)
    untrained = save_safetensors(ConfidencePredictor(96, latent_dim=16), root / "untrained.safetensors",
                                 {"layer": 4, "target": "depth", "image_size": [224, 224], "segment_length": 2})
    settings = {"cache_dir": str(cache), "layer": 4, "target": "depth", "loss": "ranking", "group": [3, 3],
                "merge_ratios": [0.5]}
    outcomes = []
    for name, checkpoint in (("trained", PREDICTOR), ("untrained", untrained)):
        run_dir = root / "out" / "runs" / name
        run_dir.mkdir(parents=True)
        (run_dir / LOG).write_text("")
        metrics = evaluate_checkpoint(str(checkpoint), settings, (3, 3), (0.5,))
        result = {"args": [], "steps": 1, "best_checkpoint": str(checkpoint), "metrics": metrics, "wall_time_s": 1.0}
        run = Run(name, name, {"model.latent_dim": name}, 0, [], run_dir, settings)
        outcomes.append(Outcome(run, "skipped", result, run_dir / LOG))
    figures = []
    save = downstream.save_figure
    downstream.save_figure = lambda fig, path, sidecar: (figures.append(sidecar), save(fig, path, sidecar))
    try:
        spec = {"grid": {"model.latent_dim": ["trained", "untrained"]}, "seeds": [0], "eval_groups": [],
                "ratios": [0.5], "downstream": True}
        assert cli.report_sweep(root / "out", spec, outcomes) == 0
    finally:
        downstream.save_figure = save
    return root / "out", outcomes, figures


def test_results_csv_has_the_downstream_columns(sweep: tuple[Path, list[Outcome], list]) -> None:
    out, outcomes, _ = sweep
    with (out / "results.csv").open() as f:
        rows = {r["run"]: r for r in csv.DictReader(f)}
    (baselines,) = json.loads((out / "downstream_baselines.json").read_text()).values()
    assert set(baselines) == set(downstream.BASELINES)
    best, worst = (baselines[b]["vs_dense_absrel_all"] for b in ("smoothness_oracle", "inverted_smoothness_oracle"))
    for outcome in outcomes:
        kept = json.loads((outcome.run.dir / "eval" / "downstream.json").read_text())
        assert kept["checkpoint"] == outcome.result["best_checkpoint"]
        assert set(kept["scorers"]) == {"predictor", downstream.COMBINED}  # a confidence predictor: also combined
        predictor = kept["scorers"]["predictor"]
        row = rows[outcome.run.name]
        for column, metric in downstream.COLUMNS.items():
            if metric != "bound_position":
                assert float(row[column]) == pytest.approx(predictor[metric], rel=1e-5, nan_ok=True)
        position = (predictor["vs_dense_absrel_all"] - best) / (worst - best)
        assert float(row["depth_bound_position@0.5"]) == pytest.approx(position, rel=1e-5)
        assert 0 < float(row["depth_dense_l1_all@0.5"]) and 0 < float(row["depth_dense_absrel_all@0.5"])
        assert math.isfinite(float(row["depth_gt_change_delta_all@0.5"]))
    assert (out / "iou_vs_depth_error.png").is_file()
    assert best < baselines["random"]["vs_dense_absrel_all"] < worst


def test_summary_and_figure(sweep: tuple[Path, list[Outcome], list]) -> None:
    out, outcomes, (sidecar,) = sweep
    text = (out / "summary.md").read_text()
    assert "## downstream: the merged teacher at p = 0.5, 3x3 groups (test split)" in text
    assert "| baseline: teacher (oracle) |" in text
    (panel,) = sidecar["panels"]
    points = {line["label"]: line for line in panel["lines"]}
    for outcome in outcomes:
        kept = json.loads((outcome.run.dir / "eval" / "downstream.json").read_text())["scorers"]
        iou = outcome.result["metrics"]["iou_p50"]
        fidelity = kept["predictor"]["vs_dense_absrel_all"]
        assert f"| {outcome.run.name} | 1 | {iou:.3f} |" in text
        assert f"| {outcome.run.name} + dispersion | 1 | {iou:.3f} |" in text
        line = points[f"{outcome.run.variant}: each run"]
        assert line["x"] == pytest.approx([iou]) and line["y"] == pytest.approx([fidelity])
    assert outcomes[0].result["metrics"]["iou_p50"] > outcomes[1].result["metrics"]["iou_p50"]
    references = [r["label"] for r in panel["references"]]
    assert len(references) == len(downstream.BASELINES)
    assert any(r.startswith("baseline: best bound: smoothness_oracle") for r in references)


def test_evaluate_keeps_the_downstream_section_of_a_sweep_measured_downstream(sweep, tmp_path) -> None:
    """`come-sweep evaluate --group ...` without --downstream on a sweep that has it keeps the section (its
    measurements are kept per checkpoint): a new group size does not cost the depth report."""
    out, outcomes, _ = sweep
    moved = tmp_path / "sweep"
    shutil.copytree(out, moved)
    for outcome in outcomes:
        run_dir = moved / "runs" / outcome.run.name
        checkpoint = str(shutil.copy(outcome.result["best_checkpoint"], run_dir / "best.safetensors"))
        (run_dir / "result.json").write_text(json.dumps({**outcome.result, "best_checkpoint": checkpoint}))
    spec = {"grid": {"model.latent_dim": ["trained", "untrained"]}, "seeds": [0], "eval_groups": [],
            "ratios": [0.5], "downstream": True}
    (moved / "sweep.json").write_text(json.dumps({"spec": spec, "runs": [o.run.to_json() for o in outcomes]}))
    assert cli.main(["evaluate", "--sweep", str(moved), "--group", "2x2"]) == 0
    text = (moved / "summary.md").read_text()
    assert "## group 2x2" in text and "## downstream: the merged teacher at p = 0.5, 3x3 groups" in text
    assert json.loads((moved / "sweep.json").read_text())["spec"]["downstream"] is True
