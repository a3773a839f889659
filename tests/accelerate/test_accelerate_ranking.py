"""Issue 14's key check: on unseen generated scenes, merged depth error against the dense model at p = 0.5 (3x3),
per scorer: the oracle (teacher confidence), the shipped predictor, random merging and the inverted oracle."""

from __future__ import annotations

import statistics

import pytest

from come_distill.accelerate.run import AccelerateConfig, prepare, run
from come_distill.accelerate.scorers import TINY_PREDICTOR as PREDICTOR
from come_distill.demo.synthetic import generate_dataset

SCORERS = ("teacher", "predictor", "random", "inverted_teacher")


@pytest.fixture(scope="module")
def errors(tmp_path_factory: pytest.TempPathFactory) -> dict[str, float]:
    """Mean L1 of the merged depth against the dense depth (all valid pixels) at p = 0.5, 3x3, per scorer."""
    root = tmp_path_factory.mktemp("heldout")
    # envs the predictor never saw (it was trained on pred000..pred007, seed 0), another seed
    generate_dataset(root, envs=("heldout0", "heldout1", "heldout2"), trajectories_per_env=1, frames=4,
                     size=(224, 299), difficulties=("Easy",), seed=7)
    cfg = AccelerateConfig(data=root, out=root / "out", predictor=PREDICTOR, scorers=SCORERS, ratios=(0.5,),
                           split="all", segment_length=4, timing_segments=0, device="cpu")
    result = run(cfg, prepare(cfg))
    assert len({m["segment"] for m in result.measurements}) == 3 and not result.skipped
    errors = {s: [m["vs_dense_l1_all"] for m in result.measurements if m["scorer"] == s] for s in SCORERS}
    return {s: statistics.fmean(values) for s, values in errors.items()}


@pytest.mark.xfail(strict=True, reason="measured the other way round on vggt-tiny-synthetic (docs/accelerate.md): its "
                   "low confidence marks depth edges and far structure, where a 3x3 group mean loses the most depth, "
                   "and its high confidence smooth near ground, where it loses the least")
def test_issue_ranking_against_dense(errors: dict[str, float]) -> None:
    assert errors["teacher"] <= errors["predictor"] < errors["random"] < errors["inverted_teacher"], errors


def test_predictor_merges_like_the_oracle(errors: dict[str, float]) -> None:
    """What distillation is for: the predictor's merges cost what the oracle's cost, unlike random merging's."""
    assert abs(errors["predictor"] - errors["teacher"]) < abs(errors["random"] - errors["teacher"]), errors
