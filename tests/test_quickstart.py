"""come-quickstart's arguments: its default config is found from any folder, a missing one stops it at once."""

from __future__ import annotations

import pytest

from come_distill.quickstart import DEFAULT_CONFIG, main


def test_default_config_is_the_checkouts_tiny_yaml():
    assert DEFAULT_CONFIG.is_file() and DEFAULT_CONFIG.parent.name == "configs"


def test_missing_config_stops_before_any_work(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as info:
        main(["--config", "nowhere/tiny.yaml", "--out", str(tmp_path / "qs")])
    assert info.value.code == 2
    assert "come-train config nowhere/tiny.yaml does not exist" in capsys.readouterr().err
    assert not (tmp_path / "qs").exists()
