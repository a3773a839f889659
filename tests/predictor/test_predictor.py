"""ConfidencePredictor: reference key compatibility, golden output, Co-Me format round trip."""

import json
import shutil

import numpy as np
import pytest
import torch

from come_distill.predictor import ConfidencePredictor, expp1

from reference import reference_file, reference_state_dict

REFERENCE_KEYS = [
    "proj1.weight", "proj1.bias",
    "block.norm1.weight", "block.norm1.bias",
    "block.attn.qkv.weight", "block.attn.qkv.bias",
    "block.attn.proj.weight", "block.attn.proj.bias",
    "block.norm2.weight", "block.norm2.bias",
    "block.mlp.fc1.weight", "block.mlp.fc1.bias",
    "block.mlp.fc2.weight", "block.mlp.fc2.bias",
    "proj2.0.weight", "proj2.0.bias",
    "proj2.2.weight", "proj2.2.bias",
]  # fmt: skip


@pytest.fixture
def come_dir(tmp_path):
    """The released Co-Me VGGT predictor laid out as the runtime expects it."""
    shutil.copy(reference_file("come_vggt_predictor_step2000.pth"), tmp_path / "checkpoint.pth")
    shutil.copy(reference_file("come_vggt_predictor_config.json"), tmp_path / "config.json")
    return tmp_path


def test_keys_and_shapes_match_the_reference():
    model = ConfidencePredictor(1024)
    reference = torch.load(reference_file("come_vggt_predictor_step2000.pth"), map_location="cpu", weights_only=True)
    assert list(model.state_dict()) == REFERENCE_KEYS == list(reference)
    assert {k: v.shape for k, v in model.state_dict().items()} == {k: v.shape for k, v in reference.items()}


def test_loads_released_checkpoint_strictly(come_dir):
    reference = torch.load(come_dir / "checkpoint.pth", map_location="cpu", weights_only=True)
    for path in (come_dir, come_dir / "checkpoint.pth"):
        model = ConfidencePredictor.from_come(path)
        assert model.config["in_dim"] == 1024 and model.config["latent_dim"] == 128
        for key, value in model.state_dict().items():
            assert value.dtype == torch.float32
            torch.testing.assert_close(value, reference[key].float(), rtol=0, atol=0)
    scores = model.eval()(torch.randn(1, 2, 4, 5, 1024, dtype=torch.float16))
    assert scores.shape == (1, 2, 4, 5) and scores.dtype == torch.float32 and scores.isfinite().all()


def test_reproduces_golden_confidence():
    golden = np.load(reference_file("predictor_golden.npz"))
    model = ConfidencePredictor(384).eval()
    model.load_state_dict(reference_state_dict(model, prefix="predictor."), strict=True)
    features, expected = torch.from_numpy(golden["features"]), torch.from_numpy(golden["confidence"])
    with torch.no_grad():
        # The golden treats its 3 frames as one segment (attention across frames): B=1, S=3.
        confidence = expp1(model(features[None]))[0]
        per_frame = expp1(model(features[:, None]))[:, 0]
    assert ((confidence - expected).abs() / expected.abs()).max() <= 1e-5
    assert ((per_frame - expected).abs() / expected.abs()).max() > 1e-2


def test_attention_spans_the_whole_segment():
    model = ConfidencePredictor(8, latent_dim=16).eval()
    features = torch.randn(1, 2, 3, 4, 8)
    changed = features.clone()
    changed[0, 1] += 1.0
    with torch.no_grad():
        assert not torch.allclose(model(features)[0, 0], model(changed)[0, 0])


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(num_registers=4),
        dict(latent_dim=32, mlp_ratio=4.0, num_heads=4, kernel_size=5),
        dict(latent_dim=24, num_heads=3, kernel_size=1, num_registers=1),
    ],
)
def test_configurations(kwargs):
    model = ConfidencePredictor(12, **kwargs).eval()
    scores = model(torch.randn(2, 3, 5, 6, 12))
    assert scores.shape == (2, 3, 5, 6) and scores.isfinite().all()
    scores.sum().backward()
    assert all(p.grad is not None for p in model.parameters())
    if kwargs.get("num_registers"):
        assert model.register_token.shape == (1, kwargs["num_registers"], model.config["latent_dim"])


def test_rejects_bad_configurations():
    with pytest.raises(ValueError, match="odd"):
        ConfidencePredictor(8, kernel_size=2)
    with pytest.raises(ValueError, match="divisible"):
        ConfidencePredictor(8, latent_dim=10, num_heads=3)


@pytest.mark.parametrize("num_registers", [0, 2])
def test_come_round_trip(tmp_path, num_registers):
    model = ConfidencePredictor(16, latent_dim=32, num_registers=num_registers).eval()
    with torch.no_grad():
        if num_registers:
            model.register_token.normal_()
        for p in model.parameters():
            p.copy_(p.to(torch.bfloat16).float())  # exactly representable in the bfloat16 file
    model.to_come(tmp_path, layer=15, loss="ranking", image_size=(518, 518), segment_length=32, lr=1e-3)
    written = torch.load(tmp_path / "checkpoint.pth", map_location="cpu", weights_only=True)
    assert all(v.dtype == torch.bfloat16 for v in written.values())
    assert set(written) == set(REFERENCE_KEYS) | ({"register_token"} if num_registers else set())
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["predictor_dims"] == [16, 32, 1]
    assert config["predictor_active"] == "expp1"
    assert config["predictor_num_register"] == num_registers
    assert config["loss_function"] == "pairwise-rank"
    assert config["inject_block_idx"] == 14
    assert config["train_target"] == "Distill_DepthConf"
    assert config["infer_size"] == [518, 518]
    loaded = ConfidencePredictor.from_come(tmp_path).eval()
    features = torch.randn(1, 2, 4, 4, 16)
    with torch.no_grad():
        torch.testing.assert_close(loaded(features), model(features), rtol=0, atol=0)


def test_to_come_refuses_what_the_runtime_cannot_read(tmp_path):
    with pytest.raises(ValueError, match="cannot express"):
        ConfidencePredictor(8, kernel_size=5).to_come(tmp_path, layer=15, loss="ranking")
    with pytest.raises(ValueError, match="losses"):
        ConfidencePredictor(8).to_come(tmp_path, layer=15, loss="huber")
    ConfidencePredictor(8).to_come(tmp_path, layer=None, loss="mse")
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["loss_function"] == "mse" and config["inject_block_idx"] is None


def _rewrite(come_dir, edit_state=None, edit_config=None):
    """Apply edits to the copied reference checkpoint or config."""
    state = torch.load(come_dir / "checkpoint.pth", map_location="cpu", weights_only=True)
    config = json.loads((come_dir / "config.json").read_text())
    if edit_state:
        edit_state(state)
    if edit_config:
        edit_config(config)
    torch.save(state, come_dir / "checkpoint.pth")
    (come_dir / "config.json").write_text(json.dumps(config))


@pytest.mark.parametrize(
    "edit_state, edit_config, message",
    [
        (lambda s: s.pop("proj2.2.bias"), None, r"missing keys \['proj2.2.bias'\]"),
        (lambda s: s.update(extra=torch.zeros(1)), None, r"unexpected keys \['extra'\]"),
        (None, lambda c: c.update(predictor_dims=[768, 128, 1]), r"wrong shapes \['proj1.weight"),
        (None, lambda c: c.update(predictor_num_register=2), r"missing keys \['register_token'\]"),
        (None, lambda c: c.update(predictor_dims=[1024, 128]), "predictor_dims must be"),
    ],
)
def test_clear_errors_for_mismatched_checkpoints(come_dir, edit_state, edit_config, message):
    _rewrite(come_dir, edit_state, edit_config)
    with pytest.raises(ValueError, match=message):
        ConfidencePredictor.from_come(come_dir)


def test_missing_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="checkpoint.pth"):
        ConfidencePredictor.from_come(tmp_path)
