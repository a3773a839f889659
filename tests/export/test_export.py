"""Export: Lightning checkpoint -> Co-Me / safetensors -> back, and the come-export command line."""

import json
import shutil
from dataclasses import replace

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file

from come_distill.export.cli import SAFETENSORS_NAME, main
from come_distill.predictor import ConfidencePredictor
from come_distill.predictor.io import PREDICTOR_KEYS, load_predictor
from come_distill.predictor.record import PredictorRecord, Provenance

from reference import reference_file

HPARAMS = dict(
    in_dim=16,
    latent_dim=32,
    mlp_ratio=2.0,
    num_heads=1,
    kernel_size=3,
    num_registers=2,
    loss="ranking",
    layer=15,
    target="depth",
    image_size=[518, 518],
    segment_length=32,
    lr=1e-3,
    weight_decay=0.01,
    max_steps=2000,
    backbone="vggt",
    group=[3, 3],
    provenance={"teacher": "vggt", "teacher_config": "ef" * 32, "teacher_sha256": "cd" * 32, "cache": "ab" * 32,
                "data": "tartanair_v1 at /data (40 train segments)"},  # as the data module links it at training time
)
RECORD = PredictorRecord(Provenance(**HPARAMS["provenance"]), layer=15, target="depth", image_size=(518, 518),
                         group=(3, 3), feature_dim=16, segment_length=32, loss="ranking", lr=1e-3, weight_decay=0.01,
                         max_steps=2000, steps=2000)
"""The record every format carries back."""


@pytest.fixture
def predictor():
    """A predictor with bfloat16-representable weights, so every format round-trips exactly."""
    model = ConfidencePredictor(**{k: HPARAMS[k] for k in PREDICTOR_KEYS}).eval()
    with torch.no_grad():
        model.register_token.normal_()
        for p in model.parameters():
            p.copy_(p.to(torch.bfloat16).float())
    return model


@pytest.fixture
def lightning_ckpt(tmp_path, predictor):
    """A checkpoint laid out as the LightningModule writes it."""
    state = {f"predictor.{k}": v for k, v in predictor.state_dict().items()}
    state["loss_scale"] = torch.ones(1)  # other module state is ignored
    path = tmp_path / "last.ckpt"
    torch.save({"state_dict": state, "hyper_parameters": HPARAMS, "epoch": 3, "global_step": 2000}, path)
    return path


def scores(model):
    """Scores on fixed features."""
    with torch.no_grad():
        return model(torch.randn(2, 3, 4, 5, 16, generator=torch.Generator().manual_seed(0)))


def test_load_lightning(lightning_ckpt, predictor):
    model, record = load_predictor(lightning_ckpt)
    assert model.config == {k: HPARAMS[k] for k in PREDICTOR_KEYS}
    assert record == replace(RECORD, format="lightning")
    assert torch.equal(scores(model.eval()), scores(predictor))


@pytest.mark.parametrize("fmt", ["come", "safetensors"])
def test_export_and_load_back(tmp_path, lightning_ckpt, predictor, fmt):
    out = tmp_path / "out"
    assert main([str(lightning_ckpt), "--format", fmt, "--out", str(out)]) == 0
    path = out if fmt == "come" else out / SAFETENSORS_NAME
    model, record = load_predictor(path)
    assert torch.equal(scores(model.eval()), scores(predictor))
    assert record == replace(RECORD, format=fmt)
    if fmt == "come":
        config = json.loads((out / "config.json").read_text())
        assert config["inject_block_idx"] == 14 and config["loss_function"] == "pairwise-rank"
        assert ConfidencePredictor.from_come(out / "checkpoint.pth").config == model.config


def test_safetensors_metadata(tmp_path, lightning_ckpt):
    assert main([str(lightning_ckpt), "--format", "safetensors", "--out", str(tmp_path)]) == 0
    with safe_open(str(tmp_path / SAFETENSORS_NAME), framework="pt") as f:
        metadata = f.metadata()
        assert all(f.get_tensor(k).dtype == torch.float32 for k in f.keys())
    assert metadata["schema"] == "come-distill-predictor/1"
    assert {k: json.loads(metadata[k]) for k in PREDICTOR_KEYS} == {k: HPARAMS[k] for k in PREDICTOR_KEYS}
    assert {k: json.loads(v) for k, v in metadata.items() if k not in PREDICTOR_KEYS + ("schema",)} == RECORD.to_info()
    assert json.loads(metadata["teacher_sha256"]) == "cd" * 32 and json.loads(metadata["training_cache"]) == "ab" * 32


def test_released_come_predictor_converts_both_ways(tmp_path):
    come = tmp_path / "come"
    come.mkdir()
    shutil.copy(reference_file("come_vggt_predictor_step2000.pth"), come / "checkpoint.pth")
    shutil.copy(reference_file("come_vggt_predictor_config.json"), come / "config.json")
    original, record = load_predictor(come)
    assert record.layer == 15 and record.loss == "ranking" and record.target == "depth"
    assert record.provenance == Provenance()  # the release records no teacher: unknown, not guessed
    assert main([str(come), "--format", "safetensors", "--out", str(tmp_path / "st")]) == 0
    assert main([str(tmp_path / "st" / SAFETENSORS_NAME), "--format", "come", "--out", str(tmp_path / "back")]) == 0
    back = torch.load(tmp_path / "back" / "checkpoint.pth", map_location="cpu", weights_only=True)
    released = torch.load(come / "checkpoint.pth", map_location="cpu", weights_only=True)
    assert list(back) == list(released) and all(torch.equal(back[k], released[k]) for k in released)
    assert load_predictor(tmp_path / "back")[1] == record


@pytest.mark.parametrize(
    "content, message",
    [
        (b"this is not a checkpoint", "is not a predictor checkpoint"),
        ({"weights": torch.zeros(2)}, "is not a predictor checkpoint: expected a Lightning checkpoint"),
        ({"state_dict": {}, "hyper_parameters": {"lr": 1.0}}, "no 'in_dim'"),
        ({"state_dict": {}, "hyper_parameters": {"in_dim": 4}}, "missing keys"),
    ],
)
def test_not_a_predictor_checkpoint(tmp_path, capsys, content, message):
    path = tmp_path / "bad.ckpt"
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        torch.save(content, path)
    with pytest.raises(ValueError, match=message):
        load_predictor(path)
    assert main([str(path), "--out", str(tmp_path / "out")]) == 2
    assert message.split(":")[0] in capsys.readouterr().err


def test_not_a_safetensors_predictor(tmp_path):
    garbage = tmp_path / "x.safetensors"
    garbage.write_bytes(b"garbage")
    with pytest.raises(ValueError, match="not a safetensors file"):
        load_predictor(garbage)
    save_file({"w": torch.zeros(1)}, str(tmp_path / "y.safetensors"))
    with pytest.raises(ValueError, match="schema"):
        load_predictor(tmp_path / "y.safetensors")


def test_cli_exit_codes(tmp_path, lightning_ckpt, capsys):
    assert main([str(tmp_path / "missing.ckpt"), "--out", str(tmp_path)]) == 2
    assert "not found" in capsys.readouterr().err
    assert main([str(lightning_ckpt), "--format", "tflite", "--out", str(tmp_path)]) == 2
    assert main([str(lightning_ckpt)]) == 2
