"""`come-accelerate --variant` and `--positions`: the merged runtime each run uses, recorded in run.json, results.csv
and segments.csv (the reference's fused runtime with rounded-down positions by default)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from come_distill.accelerate import cli
from come_distill.accelerate.report import read_results_csv
from come_distill.demo.synthetic import generate_dataset


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    data = tmp_path_factory.mktemp("scenes")
    generate_dataset(data, envs=("variant",), trajectories_per_env=1, frames=2, size=(224, 299), seed=5)
    outs = {}
    for name, extra in {"default": [], "direct": ["--variant", "direct", "--positions", "mean"]}.items():
        out = tmp_path_factory.mktemp(name) / "out"
        code = cli.main(["--data", str(data), "--out", str(out), "--split", "all", "--segment-length", "2",
                         "--layer", "4", "--scorers", "random", "--ratios", "0.5", "--group", "2x2",
                         "--timing-segments", "0", "--frames", "1", "--device", "cpu", *extra])
        assert code == 0
        outs[name] = out
    return outs


@pytest.mark.parametrize(
    ("name", "variant", "positions"), [("default", "fused", "floor"), ("direct", "direct", "mean")]
)
def test_the_settings_are_recorded_everywhere(runs, name: str, variant: str, positions: str) -> None:
    out = runs[name]
    run = json.loads((out / "run.json").read_text())
    assert (run["variant"], run["positions"]) == (variant, positions)
    (row,) = read_results_csv(out / "results.csv")
    assert (row["variant"], row["positions"]) == (variant, positions)
    with (out / "segments.csv").open() as f:
        assert {(s["variant"], s["positions"]) for s in csv.DictReader(f)} == {(variant, positions)}
    assert f"- variant: {variant}\n- positions: {positions}\n" in (out / "summary.md").read_text()


def test_the_variants_are_different_merged_models(runs) -> None:
    (fused,), (direct,) = (read_results_csv(runs[name] / "results.csv") for name in ("default", "direct"))
    assert fused["merged_share"] == direct["merged_share"] > 0 and fused["token_ratio"] == direct["token_ratio"]
    assert fused["vs_dense_l1_all"] != pytest.approx(direct["vs_dense_l1_all"], rel=1e-3)


def test_an_unknown_variant_is_refused_in_two_lines(capsys) -> None:
    assert cli.main(["--data", ".", "--out", "x", "--variant", "both"]) == 2
    assert "invalid choice: 'both'" in capsys.readouterr().err
