"""`come-export --teacher`: the teacher a predictor file does not record, filled in by its user; never overwritten."""

from __future__ import annotations

import warnings

import pytest

from come_distill.accelerate.scorers import TINY_PREDICTOR
from come_distill.backbones import build
from come_distill.export.cli import SAFETENSORS_NAME, main
from come_distill.predictor.io import load_predictor, save_safetensors
from come_distill.predictor.record import PredictorRecord, Provenance, check_teacher

TEACHER = "vggt-tiny-synthetic"


@pytest.fixture(scope="module")
def unrecorded(tmp_path_factory):
    """The shipped tiny predictor's weights in a file that records no teacher (as an older export)."""
    model, record = load_predictor(TINY_PREDICTOR)
    bare = PredictorRecord(layer=record.layer, target=record.target, image_size=record.image_size, loss=record.loss)
    return save_safetensors(model, tmp_path_factory.mktemp("p") / "old.safetensors", bare)


def test_the_named_teacher_is_recorded_and_then_checked_without_a_word(unrecorded, tmp_path):
    assert main([str(unrecorded), "--teacher", TEACHER, "--format", "safetensors", "--out", str(tmp_path)]) == 0
    model, record = load_predictor(tmp_path / SAFETENSORS_NAME)
    teacher = build(TEACHER)
    assert record.provenance == Provenance.of_teacher(teacher) and record.feature_dim == 96
    assert record.layer == 4 and record.loss == "ranking"  # the rest of the record as it was
    before = load_predictor(unrecorded)[0].state_dict()
    assert all(value.equal(before[name]) for name, value in model.state_dict().items())
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "not checked" warning left
        check_teacher(record, teacher, "p")


def test_a_file_that_records_another_teacher_is_refused_and_nothing_written(unrecorded, tmp_path, capsys):
    stamped = tmp_path / "stamped"
    assert main([str(unrecorded), "--teacher", TEACHER, "--format", "safetensors", "--out", str(stamped)]) == 0
    out = tmp_path / "out"
    assert main([str(stamped / SAFETENSORS_NAME), "--teacher", "vggt-tiny", "--format", "come", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"records another teacher than vggt-tiny (teacher: predictor '{TEACHER}', teacher 'vggt-tiny'" in err
    assert "nothing was written" in err and not out.exists()


def test_a_teacher_of_another_width_is_refused(unrecorded, tmp_path, capsys):
    out = tmp_path / "o"
    assert main([str(unrecorded), "--teacher", "da3-tiny", "--format", "safetensors", "--out", str(out)]) == 2
    assert "feature dim: predictor 96, teacher 64" in capsys.readouterr().err and not out.exists()


def test_a_teacher_checkpoint_alone_is_a_usage_error(unrecorded, tmp_path, capsys):
    assert main([str(unrecorded), "--teacher-checkpoint", "w.safetensors", "--out", str(tmp_path / "o")]) == 2
    assert "--teacher-checkpoint needs --teacher" in capsys.readouterr().err
