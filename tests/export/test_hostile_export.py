"""Hostile inputs to come-export and the predictor loaders: non-finite weights, a bad pickle, text files."""

from __future__ import annotations

import json
import pickle

import pytest
import torch

from come_distill.export.cli import export
from come_distill.export.cli import main as come_export
from come_distill.predictor import ConfidencePredictor
from come_distill.predictor.io import load_predictor, save_safetensors
from come_distill.training.cli import main as come_train

from synthetic_cache import make_cache

HPARAMS = {"in_dim": 16, "latent_dim": 8, "layer": 4, "loss": "ranking", "target": "depth"}


def poisoned(value: float) -> ConfidencePredictor:
    model = ConfidencePredictor(in_dim=16, latent_dim=8)
    with torch.no_grad():
        model.proj2[0].weight.view(-1)[0] = value
    return model


def lightning_ckpt(path, model: ConfidencePredictor, **extra):
    state = {f"predictor.{k}": v for k, v in model.state_dict().items()}
    torch.save({"state_dict": state, "hyper_parameters": {**HPARAMS, **extra}, "global_step": 10}, path)
    return path


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_non_finite_weights_are_refused_at_export_and_at_load(tmp_path, capsys, value):
    ckpt = lightning_ckpt(tmp_path / "diverged.ckpt", poisoned(value))
    assert come_export([str(ckpt), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "non-finite weights (inf or NaN) in proj2.0.weight" in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()
    with pytest.raises(ValueError, match="non-finite"):
        export(poisoned(value), {"loss": "ranking", "layer": 4}, "safetensors", tmp_path / "mem")
    assert not (tmp_path / "mem").exists()

    # files written before this check (or by hand) are refused when loaded, in every format
    model = poisoned(value)
    st = save_safetensors(model, tmp_path / "st" / "p.safetensors", HPARAMS)
    come = tmp_path / "come"
    come.mkdir()
    ok = ConfidencePredictor(in_dim=16, latent_dim=8).to_come(come, layer=4, loss="ranking")
    torch.save({k: v.to(torch.bfloat16) for k, v in model.state_dict().items()}, ok / "checkpoint.pth")
    for path in (ckpt, st, come):
        with pytest.raises(ValueError, match="non-finite weights"):
            load_predictor(path)


def test_a_diverged_checkpoint_is_refused_by_come_train_test(tmp_path, capsys):
    cache = make_cache(tmp_path / "c", counts={"train": 2, "val": 2, "test": 2})
    ckpt = lightning_ckpt(tmp_path / "d.ckpt", poisoned(float("nan")), image_size=[126, 168], backbone="synthetic",
                          segment_length=4)
    assert come_train(["test", "--data.cache_dir", str(cache), "--model.latent_dim", "8", "--ckpt_path", str(ckpt),
                       "--trainer.logger", "false", "--trainer.default_root_dir", str(tmp_path),
                       "--data.num_workers", "0"]) == 2
    assert "non-finite weights" in capsys.readouterr().err


def test_a_come_folder_with_a_bad_pickle_or_a_text_config_is_a_message(tmp_path, capsys):
    come = ConfidencePredictor(in_dim=16, latent_dim=8).to_come(tmp_path / "come", layer=4, loss="ranking")
    (come / "checkpoint.pth").write_bytes(pickle.dumps({"not": "a zip"}) + b"garbage")
    assert come_export([str(come), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "cannot be read as a Co-Me predictor" in err and "Traceback" not in err
    assert "UnpicklingError" in err or "zip" in err.lower()

    ConfidencePredictor(in_dim=16, latent_dim=8).to_come(come, layer=4, loss="ranking")
    (come / "config.json").write_text("this is not json\n")
    assert come_export([str(come), "--out", str(tmp_path / "out")]) == 2
    assert "is not a Co-Me config.json (not JSON" in capsys.readouterr().err
    (come / "config.json").write_text(json.dumps([1, 2]))
    assert come_export([str(come), "--out", str(tmp_path / "out")]) == 2
    assert "a JSON list, not an object" in capsys.readouterr().err


def test_a_text_file_as_checkpoint_is_a_message(tmp_path, capsys):
    for name in ("notes.ckpt", "notes.safetensors", "notes.pth"):
        path = tmp_path / name
        path.write_text("hello\n")
        assert come_export([str(path), "--out", str(tmp_path / "out")]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"come-export: error: {path}") and "Traceback" not in err
