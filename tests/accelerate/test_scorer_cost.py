"""come-accelerate with the dispersion scorers, the depth bounds and a combined scorer: every scorer's cost per
segment (GFLOPs counted and by hand, milliseconds) beside the teacher's, and the default scorer list."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from come_distill.accelerate import cli
from come_distill.accelerate.cost import count_flops
from come_distill.accelerate.data import load_sample, plan
from come_distill.accelerate.report import read_results_csv
from come_distill.accelerate.run import AccelerateConfig
from come_distill.accelerate.scorers import DEFAULT_SCORERS, TINY_PREDICTOR
from come_distill.backbones import build
from come_distill.demo.synthetic import generate_dataset
from come_distill.evaluation.baselines import dispersion_flops
from come_distill.evaluation.scorers import SCORERS
from come_distill.merging import run_dense
from come_distill.predictor.io import load_predictor

SCORERS_RUN = ("predictor", "dispersion", "dispersion_cosine", "smoothness_oracle", "combined:predictor+dispersion@0.5")


@pytest.fixture(scope="module")
def finished(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("scenes")
    generate_dataset(root, envs=("cost",), trajectories_per_env=1, frames=2, size=(224, 299), seed=4)
    out = tmp_path_factory.mktemp("run") / "out"
    code = cli.main(["--predictor", str(TINY_PREDICTOR), "--data", str(root), "--out", str(out), "--split", "all",
                     "--segment-length", "2", "--scorers", *SCORERS_RUN, "--ratios", "0.5", "--timing-repeats", "2",
                     "--timing-warmup", "0", "--frames", "1", "--device", "cpu"])
    assert code == 0
    return root, out


def test_each_scorer_costs_its_counted_and_hand_counted_flops_and_its_time(finished) -> None:
    root, out = finished
    rows = {row["scorer"]: row for row in read_results_csv(out / "results.csv")}
    assert list(rows) == list(SCORERS_RUN)
    teacher = build("vggt-tiny-synthetic")
    segment = plan(root, "all", None, None, 2, 1, (0.8, 0.1, 0.1), 0, None, (), ())[0]
    sample = load_sample(segment, (224, 224), teacher.patch_size)
    features = run_dense(teacher, sample.images[None], layer=4).features
    predictor = load_predictor(TINY_PREDICTOR)[0].eval()
    with torch.no_grad():
        predictor_flops = count_flops(lambda: predictor(features))
    shape = tuple(features.shape)
    assert shape == (1, 2, 16, 16, 96) and predictor_flops > 0
    expected = {
        "predictor": predictor_flops,
        "dispersion": 2 * 16 * 16 * (96 * 4 + 1),
        "dispersion_cosine": dispersion_flops(shape, "cosine"),
        "smoothness_oracle": 0,  # reads the dense run, which it does not count
        "combined:predictor+dispersion@0.5": predictor_flops + dispersion_flops(shape, "raw"),
    }
    for name, flops in expected.items():
        assert rows[name]["scorer_gflops"] == pytest.approx(flops / 1e9, rel=1e-5), name
        assert 0 < rows[name]["scorer_ms"] < rows[name]["dense_ms"], name
    summary = (out / "summary.md").read_text()
    table = summary.split("## what each scorer costs per segment\n\n", 1)[1].splitlines()
    assert table[0] == "| scorer | group | scorer GFLOPs | scorer ms | dense teacher ms |"
    assert table[2].startswith(f"| predictor | 3x3 | {predictor_flops / 1e9:.4f} | ")
    assert len(table) == 2 + len(SCORERS_RUN)


def test_the_default_list_has_the_dispersion_scorers_and_both_bounds() -> None:
    assert AccelerateConfig(Path(), Path()).scorers == DEFAULT_SCORERS
    assert {"dispersion", "dispersion_layernorm", "dispersion_cosine"} <= set(DEFAULT_SCORERS)
    bounds = [name for name in DEFAULT_SCORERS if SCORERS[name].reads_dense]
    assert bounds == ["teacher", "inverted_teacher", "smoothness_oracle", "inverted_smoothness_oracle"]


def test_a_combined_scorer_without_a_predictor_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    (tmp_path / "data").mkdir()
    code = cli.main(["--data", str(tmp_path / "data"), "--out", str(tmp_path / "o"),
                     "--scorers", "combined:predictor+random"])
    assert code == 2 and "needs --predictor" in capsys.readouterr().err
    assert cli.main(["--data", str(tmp_path), "--out", str(tmp_path / "o"), "--scorers", "combined:random+nope"]) == 2
    assert "unknown scorer 'combined:random+nope'" in capsys.readouterr().err
