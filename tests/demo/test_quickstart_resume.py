"""Generated scenes are written whole or not at all and reused only with their options (come-quickstart's step 1),
and the quick start's counts are checked where they enter."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from come_distill.demo.quickstart import MARK, main
from come_distill.demo.synthetic import ENV_NAMES, dataset, generate_dataset
from come_distill.demo.synthetic.dataset import GENERATED, generate_once

SMALL = {"envs": ("a", "b"), "trajectories_per_env": 2, "frames": 6, "size": (96, 128), "seed": 1}


def files(root: Path) -> dict[str, str]:
    """sha256 of every file under `root` but the marker, by relative path."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.name != GENERATED}


def test_scenes_are_written_whole_and_reused_only_with_their_options(tmp_path):
    root = tmp_path / "scenes"
    assert generate_once(root, **SMALL) is True
    recorded = json.loads((root / GENERATED).read_text())
    assert recorded["frames"] == 6 and recorded["envs"] == ["a", "b"] and recorded["kinds"]  # defaults recorded too
    written = {p: p.stat().st_mtime_ns for p in root.rglob("*")}
    assert generate_once(root, **SMALL) is False  # the same options: reused as it is
    with pytest.raises(ValueError, match=r"other options \(frames: 6 there, 7 asked\)"):
        generate_once(root, **{**SMALL, "frames": 7})
    with pytest.raises(ValueError, match=r"envs: \['a', 'b'\] there, \['a'\] asked.*seed: 1 there, 0 asked"):
        generate_once(root, **{**SMALL, "envs": ("a",), "seed": 0})
    assert {p: p.stat().st_mtime_ns for p in root.rglob("*")} == written  # nothing touched


def test_a_generation_stopped_half_way_leaves_nothing_and_the_next_one_starts_again(tmp_path, monkeypatch):
    root = tmp_path / "scenes"
    saved = []
    real_save = np.save

    def ctrl_c_on_the_fifth_depth(path, array, *args, **kwargs):  # a Ctrl-C during the rendering
        if len(saved) == 4:
            raise KeyboardInterrupt
        saved.append(path)
        real_save(path, array, *args, **kwargs)

    with monkeypatch.context() as patch:
        patch.setattr(dataset.np, "save", ctrl_c_on_the_fifth_depth)
        with pytest.raises(KeyboardInterrupt):
            generate_once(root, **SMALL)
    partial = tmp_path / ".scenes.partial"
    assert not root.exists() and partial.is_dir() and any(partial.rglob("*.png"))  # stopped inside the rendering

    assert generate_once(root, **SMALL) is True
    assert not partial.exists()
    generate_dataset(tmp_path / "whole", **SMALL)
    assert files(root) == files(tmp_path / "whole")  # the same scenes as one uninterrupted run, nothing left over


def test_a_folder_without_the_record_is_refused(tmp_path):
    root = tmp_path / "scenes"
    generate_dataset(root, **{**SMALL, "envs": ("a",), "trajectories_per_env": 1})  # e.g. an older run's half
    before = files(root)
    with pytest.raises(ValueError, match="holds no complete generated dataset"):
        generate_once(root, **SMALL)
    assert files(root) == before
    (tmp_path / "empty").mkdir()
    assert generate_once(tmp_path / "empty", **SMALL) is True  # an empty folder is filled


def test_the_quick_start_refuses_scenes_of_other_options(tmp_path, capsys):
    out = tmp_path / "qs"
    generate_once(out / "tartanair", envs=ENV_NAMES[:1], trajectories_per_env=1, frames=8, size=(480, 640),
                  difficulties=("Easy",), seed=0)  # what `come-quickstart --envs 1 --trajectories 1 --frames 8` makes
    assert main(["--out", str(out), "--envs", "1", "--trajectories", "1", "--frames", "9"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err[0].startswith(f"come-quickstart: error: {out / 'tartanair'} holds scenes generated with other options")
    assert "frames: 8 there, 9 asked" in err[0] and len(err) == 2
    assert sorted(p.name for p in out.iterdir()) == [MARK, "tartanair"]  # stopped before the cache


@pytest.mark.parametrize("flags, expected", [
    (["--envs", "0"], "argument --envs: must be at least 1, got 0"),
    (["--envs", "-1"], "argument --envs: must be at least 1, got -1"),
    (["--envs", str(len(ENV_NAMES) + 1)], f"at most {len(ENV_NAMES)} environments"),
    (["--trajectories", "0"], "argument --trajectories: must be at least 1"),
    (["--frames", "7"], "argument --frames: must be at least 8"),
])
def test_bad_counts_stop_the_quick_start_before_any_work(tmp_path, capsys, flags, expected):
    assert main(["--out", str(tmp_path / "qs"), *flags]) == 2
    assert expected in capsys.readouterr().err
    assert not (tmp_path / "qs").exists()
