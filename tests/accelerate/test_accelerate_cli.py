"""`come-accelerate` end to end on a small generated dataset: outputs, their values, the figure, the errors."""

from __future__ import annotations

import csv
import json
import math
import statistics
from pathlib import Path

import pytest

from come_distill.accelerate import cli
from come_distill.accelerate.figures import DEPTH_UNIT
from come_distill.accelerate.report import SEGMENT_KEYS, read_results_csv
from come_distill.accelerate.scorers import TINY_PREDICTOR as PREDICTOR
from come_distill.demo.synthetic import generate_dataset
from come_distill.predictor import ConfidencePredictor
from come_distill.predictor.io import save_safetensors

SCORERS = ("predictor", "random", "smoothness_oracle", "inverted_smoothness_oracle")


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("scenes")
    generate_dataset(root, envs=("clitest",), trajectories_per_env=2, frames=2, size=(224, 299), seed=3)
    return root


@pytest.fixture(scope="module")
def finished(data: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list]:
    """A run of two scorers and the two depth bounds at two ratios; the Figures it saved, captured before saving."""
    out = tmp_path_factory.mktemp("run") / "out"
    figures = []
    save = cli.save_figure
    cli.save_figure = lambda fig, path, sidecar=None: (figures.append((path.name, fig)), save(fig, path, sidecar))
    try:
        code = cli.main(["--predictor", str(PREDICTOR), "--data", str(data), "--out", str(out), "--split", "all",
                         "--segment-length", "2", "--scorers", *SCORERS, "--ratios", "0.3", "0.6",
                         "--timing-repeats", "1", "--timing-warmup", "0", "--frames", "2", "--device", "cpu"])
    finally:
        cli.save_figure = save
    assert code == 0
    return out, figures


def test_outputs_exist(finished: tuple[Path, list]) -> None:
    out, _ = finished
    for name in (*cli.OUTPUTS, "error_vs_speedup.json", "frames.json"):  # each figure with its sidecar
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name


def mean_of_finite(values) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return statistics.fmean(finite) if finite else math.nan


def test_results_are_the_means_of_the_segments(finished: tuple[Path, list]) -> None:
    out, _ = finished
    rows = read_results_csv(out / "results.csv")
    with (out / "segments.csv").open() as f:
        segments = list(csv.DictReader(f))
    assert [(r["scorer"], r["p"]) for r in rows] == [(s, p) for s in SCORERS for p in (0.3, 0.6)]
    for row in rows:
        mine = [s for s in segments if s["scorer"] == row["scorer"] and float(s["p"]) == row["p"]]
        assert row["segments"] == len(mine) == 2 and row["group"] == "3x3"
        for key in ("merged_share", "token_ratio", *SEGMENT_KEYS):
            expected = mean_of_finite(float(s[key]) for s in mine)
            assert (math.isnan(row[key]) and math.isnan(expected)) or row[key] == pytest.approx(expected, rel=1e-5), key
        assert 0 < row["merged_share"] < row["p"] + 0.05 and row["token_ratio"] < 1
        assert row["vs_dense_l1_all"] > 0 and row["vs_dense_absrel_all"] > 0 and 0 < row["vs_gt_delta_all"] <= 1
        assert row["gt_change_delta_all"] == pytest.approx(row["vs_gt_delta_all"] - row["dense_vs_gt_delta_all"],
                                                           abs=1e-5)  # per segment, then averaged: the same
        assert sum(row[f"groups_{k}"] for k in ("invalid", "mixed", "valid")) == pytest.approx(1.0, abs=1e-5)
        for kind in ("invalid", "mixed", "valid"):  # the data's groups: the same whoever merges
            assert row[f"groups_{kind}"] == rows[0][f"groups_{kind}"]
        assert row["speedup"] > 0 and row["dense_ms"] > 0 and row["merged_ms"] > 0
        assert 0 < row["flop_ratio"] < 1
        assert row["flop_ratio"] == row["flop_ratio_theory"]  # on the CPU the count is the theory, to the FLOP
    # more merging, fewer FLOPs
    assert rows[1]["flop_ratio"] < rows[0]["flop_ratio"] and rows[3]["flop_ratio"] < rows[2]["flop_ratio"]
    at = {(r["scorer"], r["p"]): r for r in rows}
    for p in (0.3, 0.6):  # the bounds: what they measure and where they stand
        best, worst = at["smoothness_oracle", p], at["inverted_smoothness_oracle", p]
        assert best["vs_dense_absrel_all"] < worst["vs_dense_absrel_all"]
        assert best["bound_position"] == 0.0 and worst["bound_position"] == pytest.approx(1.0)
        for scorer in ("predictor", "random"):
            expected = ((at[scorer, p]["vs_dense_absrel_all"] - best["vs_dense_absrel_all"])
                        / (worst["vs_dense_absrel_all"] - best["vs_dense_absrel_all"]))
            assert at[scorer, p]["bound_position"] == pytest.approx(expected, rel=1e-4)


def test_summary_shows_the_csv_values(finished: tuple[Path, list]) -> None:
    out, _ = finished
    text = (out / "summary.md").read_text()
    assert "merged model vs the dense model" in text and "merged model vs ground truth" in text
    assert text.index("accuracy against the ground truth") < text.index("by group kind") < text.index(
        "merged model vs the dense model")  # accuracy and fidelity first
    for row in read_results_csv(out / "results.csv"):
        cells = (f"| {row['scorer']} | {row['token_ratio']:.3f} | "
                 f"{row['vs_gt_delta_all']:.4f} ± {row['vs_gt_delta_all_ci']:.4f} | "
                 f"{row['dense_vs_gt_delta_all']:.4f} ± {row['dense_vs_gt_delta_all_ci']:.4f} | "
                 f"{row['gt_change_delta_all']:+.4f} ± {row['gt_change_delta_all_ci']:.4f} |")
        assert cells in text, cells
        fidelity = (f"| {row['vs_dense_absrel_all']:.4f} ± {row['vs_dense_absrel_all_ci']:.4f} | "
                    f"{row['bound_position']:.2f} | {row['speedup']:.2f}x | {1 / row['flop_ratio']:.2f}x "
                    f"({1 / row['flop_ratio_theory']:.2f}x) |")
        assert fidelity in text, fidelity
        details = (f"| {row['scorer']} | {row['p']:g} | {row['merged_share']:.2f} | "
                   f"{row['vs_dense_l1_unmerged']:.4f} ± {row['vs_dense_l1_unmerged_ci']:.4f} |")
        assert details in text


def test_figure_plots_the_results(finished: tuple[Path, list]) -> None:
    out, figures = finished
    rows = read_results_csv(out / "results.csv")
    fig = dict(figures)["error_vs_speedup.png"]
    sidecar = json.loads((out / "error_vs_speedup.json").read_text())
    (ax_time, ax_flops), = [fig.axes[:2]]
    panels = sidecar["panels"]
    assert [p["title"] for p in panels] == ["group 3x3: fidelity against wall-time speedup",
                                            "group 3x3: fidelity against FLOP speedup"]  # titled apart
    assert panels[0]["xlabel"] == "wall-time speedup, dense / merged time (x)"
    assert panels[1]["xlabel"].startswith("FLOP speedup, dense / merged FLOPs (x")  # as summary.md's column
    for ax, panel, x_of in ((ax_time, panels[0], lambda r: r["speedup"]),
                            (ax_flops, panels[1], lambda r: 1 / r["flop_ratio"])):
        assert "AbsRel" in panel["ylabel"] and "no unit" in panel["ylabel"]
        assert panel["references"] == [{"label": "dense model (1.0x)", "x": 1.0, "y": None}]
        assert any(line.get_xdata()[0] == 1.0 and list(line.get_xdata()) == [1.0, 1.0] for line in ax.get_lines())
        lines = {line["scorer"]: line for line in panel["lines"]}
        assert lines["smoothness_oracle"]["label"] == "best bound: smoothness_oracle"
        assert lines["inverted_smoothness_oracle"]["label"] == "worst bound: inverted_smoothness_oracle"
        curves = {c.get_label(): c for c in ax.containers}
        assert set(curves) == {line["label"] for line in lines.values()}
        for scorer, line in lines.items():
            mine = sorted((r for r in rows if r["scorer"] == scorer), key=lambda r: r["p"])
            assert line["p"] == [0.3, 0.6]
            # results.csv holds 6 significant digits
            assert line["x"] == pytest.approx([x_of(r) for r in mine], rel=1e-5)
            assert line["y"] == pytest.approx([r["vs_dense_absrel_all"] for r in mine], rel=1e-5)
            drawn = curves[line["label"]].lines[0]
            assert list(drawn.get_ydata()) == pytest.approx(line["y"]) and list(drawn.get_xdata()) == line["x"]
        labels = sorted(t.get_text() for t in ax.texts)
        assert labels == ["dense (1.0x)", "p=0.3", "p=0.6"]  # p beside the best bound's points
    frames = json.loads((out / "frames.json").read_text())
    depth = [p for p in frames["panels"] if p["colorbar"]]
    assert len(depth) == 2 and all(p["colorbar"] == DEPTH_UNIT for p in depth)  # one per frame
    shapes = {tuple(image["shape"][:2]) for p in frames["panels"] for image in p["images"]}
    assert shapes == {(224, 224)}
    assert frames["title"].endswith("at p = 0.6")  # the ratio nearest 0.5


def _fails(capsys: pytest.CaptureFixture, out: Path, argv: list[str], message: str) -> None:
    assert cli.main([*argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert message in err, err
    assert not (out / "results.csv").exists() and not (out / "summary.md").exists()


def test_errors(data: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "out"
    base = ["--data", str(data), "--split", "all", "--segment-length", "2", "--device", "cpu"]
    good = ["--predictor", str(PREDICTOR), *base]
    _fails(capsys, out, ["--predictor", str(PREDICTOR), "--data", str(tmp_path / "nowhere")], "does not exist")
    _fails(capsys, out, [*good[:-4], "--segment-length", "50", "--device", "cpu"], "no segments")
    bad = tmp_path / "bad.safetensors"
    bad.write_text("not a checkpoint")
    _fails(capsys, out, ["--predictor", str(bad), *base], "bad predictor checkpoint")
    _fails(capsys, out, ["--predictor", str(tmp_path / "missing.ckpt"), *base], "does not exist")
    _fails(capsys, out, [*good, "--layer", "5"], "differs from the layer the predictor was trained on (4)")
    other = save_safetensors(ConfidencePredictor(32, latent_dim=8), tmp_path / "other.safetensors", {"layer": 9})
    _fails(capsys, out, ["--predictor", str(other), *base], "reads 32-dim features")
    narrow = save_safetensors(ConfidencePredictor(96, latent_dim=8), tmp_path / "l9.safetensors", {"layer": 9})
    _fails(capsys, out, ["--predictor", str(narrow), *base], "layer 9 is outside 1..6")
    _fails(capsys, out, base, "needs --predictor")
    assert cli.main([*good, "--ratios", "1.5", "0.5", "--out", str(out)]) == 2  # refused where the flag enters
    assert "merge ratio '1.5' is not a number in [0, 1]" in capsys.readouterr().err
    assert not out.exists() or not any(out.iterdir())


@pytest.mark.parametrize("mode", ["drop", "pick"])
def test_pi3_with_the_ablation_switches(data: Path, tmp_path: Path, mode: str) -> None:
    """Another teacher (Pi3, built with its point head for depth), bias off, drop / pick: FLOPs as the theory says."""
    out = tmp_path / "out"
    assert cli.main(["--model", "pi3-tiny", "--layer", "4", "--data", str(data), "--out", str(out), "--split", "all",
                     "--segment-length", "2", "--image-size", "112", "--scorers", "teacher", "random", "--ratios",
                     "0.5", "--bias", "off", "--mode", mode, "--timing-segments", "0", "--device", "cpu"]) == 0
    rows = read_results_csv(out / "results.csv")
    assert [r["scorer"] for r in rows] == ["teacher", "random"]
    for row in rows:
        assert row["flop_ratio"] == row["flop_ratio_theory"] and row["flop_ratio"] < 1
        assert row["vs_dense_l1_all"] > 0 and row["token_ratio"] < 1
