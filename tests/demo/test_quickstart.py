"""come-quickstart's arguments: its default config is found from any folder, a missing one stops it at once."""

from __future__ import annotations

from pathlib import Path

import pytest

from come_distill.common.configs import resolve_config
from come_distill.demo.quickstart import DEFAULT_CONFIG, main


def test_default_config_is_the_shipped_tiny_yaml(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert resolve_config(DEFAULT_CONFIG).read_bytes() == (Path(__file__).parents[2] / "configs/tiny.yaml").read_bytes()


def test_missing_config_stops_before_any_work(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["--config", "nowhere/tiny.yaml", "--out", str(tmp_path / "qs")]) == 2
    assert "config nowhere/tiny.yaml not found: that file does not exist, and no shipped config has that name" in capsys.readouterr().err
    assert not (tmp_path / "qs").exists()


def test_an_error_it_expects_is_two_lines_and_exit_2(tmp_path, capsys):
    out = tmp_path / "qs"
    out.write_text("a file where the working folder should go")
    assert main(["--out", str(out)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err[0].startswith("come-quickstart: error: ") and str(out) in err[0]
    assert err[1] == "(come-quickstart: run with --debug or COME_DEBUG=1 to see the traceback)"
