"""The name check and the folder check every command runs on names read from files (`common.paths`): what
tarfile's extraction filters refuse is refused, links out of a folder too; `come-sweep evaluate` runs it on
the run folders its sweep.json lists."""

from __future__ import annotations

import json
import os

import pytest

from come_distill.common.paths import UnsafeNameError, check_name, inside
from come_distill.sweep.cli import main as come_sweep

HOSTILE = ["../victim.txt", "/tmp/victim.txt", "..\\victim.txt", "C:victim.txt", "", "a/../../victim.txt",
           "sub/train-000000.tar", "train-000000.tar%2F..", "x\x00.tar"]


@pytest.mark.parametrize("name", HOSTILE)
def test_check_name_refuses_what_tarfile_filters_refuse(name):
    with pytest.raises(UnsafeNameError, match="nothing was read, written or deleted"):
        check_name(name, "shard", "m.json")


@pytest.mark.parametrize("name", ["train-000000.tar", "val-r003-000012.h5", "a.b-c_d"])
def test_check_name_keeps_plain_names(name):
    assert check_name(name, "shard", "m.json") == name
    assert check_name(f"env/Easy/{name}", "key", "m.json", nested=True) == f"env/Easy/{name}"


def test_inside_refuses_a_link_out_of_its_folder(tmp_path):
    (tmp_path / "root").mkdir()
    (tmp_path / "victim.txt").write_text("mine")
    (tmp_path / "root" / "link").symlink_to(tmp_path / "victim.txt")
    (tmp_path / "root" / "near").symlink_to("link")  # a chain of links is followed to its end
    (tmp_path / "root" / "ok").symlink_to(".")
    for name in ("link", "near"):
        with pytest.raises(UnsafeNameError, match="outside"):
            inside(tmp_path / "root", name, "shard", "m.json")
    assert inside(tmp_path / "root", "ok", "shard", "m.json") == tmp_path / "root" / "ok"




@pytest.mark.parametrize("name, folder", [("../victim", "sweep/runs/seed=0"), ("seed=0", "victim")])
def test_sweep_evaluate_reads_and_writes_only_inside_its_sweep(tmp_path, capsys, name, folder):
    """A run name out of the sweep is refused; a recorded folder elsewhere is not followed (a run's folder is
    the sweep's runs/NAME, wherever the sweep ran: sweep.json's folders are relative to that place)."""
    sweep, victim = tmp_path / "sweep", tmp_path / "victim"
    sweep.mkdir()
    victim.mkdir()
    (victim / "result.json").write_text(json.dumps({"best_checkpoint": str(victim / "x.ckpt")}))
    run = {"name": name, "variant": "", "values": {}, "seed": 0, "args": [], "dir": str(tmp_path / folder)}
    spec = {"grid": {}, "seeds": [0], "eval_groups": [], "ratios": None}
    (sweep / "sweep.json").write_text(json.dumps({"spec": spec, "runs": [run]}))
    code = come_sweep(["evaluate", "--sweep", str(sweep), "--group", "2x2"])
    out, err = capsys.readouterr()
    if name.startswith(".."):
        assert code == 2 and "run folder" in err and "'..' part" in err
    else:
        assert code == 1 and f"FAILED seed=0: not finished (log: {sweep}/runs/seed=0/log.txt)" in out
    assert os.listdir(victim) == ["result.json"]
