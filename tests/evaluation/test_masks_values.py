"""come-masks' counts checked where they enter: a segment length below 1 is a two-line error, nothing written."""

from __future__ import annotations

import pytest

from come_distill.evaluation.masks_cli import main


@pytest.mark.parametrize("length", ["0", "-2"])
def test_a_segment_length_below_one_is_refused(tmp_path, capsys, length):
    (tmp_path / "frames").mkdir()
    code = main(["--model", "vggt-tiny-synthetic", "--predictor", str(tmp_path / "p.safetensors"), "--images",
                 str(tmp_path / "frames"), "--out", str(tmp_path / "out"), f"--segment-length={length}"])
    err = capsys.readouterr().err.strip().splitlines()  # refused by the parser (common.cli.count), in two lines
    assert code == 2 and err == [
        f"come-masks: error: argument --segment-length: must be at least 1, got {length} (come-masks --help lists "
        "the flags)", "(come-masks: run with --debug or COME_DEBUG=1 to see the traceback)"]
    assert not (tmp_path / "out").exists()
