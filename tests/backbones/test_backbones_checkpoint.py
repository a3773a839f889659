"""Checkpoint loading: local files and directories, strictness, ignored heads, offline Hub ids."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from come_distill.backbones import CheckpointError, build


@pytest.fixture(scope="module")
def state() -> dict[str, torch.Tensor]:
    """The tiny preset's weights (seed 0), as a released-style checkpoint would hold them."""
    return {key: value.clone() for key, value in build("vggt-tiny").model.state_dict().items()}


def save(state: dict[str, torch.Tensor], path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".safetensors":
        save_file(state, str(path))
    else:
        torch.save(state, path)
    return path


def assert_same_weights(teacher, state: dict[str, torch.Tensor]) -> None:
    loaded = teacher.model.state_dict()
    assert all(torch.equal(loaded[key], state[key]) for key in loaded)


@pytest.mark.parametrize("filename", ["model.pt", "model.safetensors"])
@pytest.mark.parametrize("as_directory", [False, True])
def test_loads_file_or_directory(tmp_path, state, filename, as_directory) -> None:
    path = save(state, tmp_path / "ckpt" / filename)
    teacher = build("vggt-tiny", checkpoint=path.parent if as_directory else path, seed=1)
    assert_same_weights(teacher, state)
    described = teacher.describe()["checkpoint"]
    assert described == {"path": str(path.resolve()), "sha256": hashlib.sha256(path.read_bytes()).hexdigest()}


def test_directory_prefers_safetensors(tmp_path, state) -> None:
    save({key: torch.zeros_like(value) for key, value in state.items()}, tmp_path / "model.pt")
    save(state, tmp_path / "model.safetensors")
    teacher = build("vggt-tiny", checkpoint=tmp_path)
    assert teacher.checkpoint.path.name == "model.safetensors"
    assert_same_weights(teacher, state)


def test_camera_and_track_heads_are_ignored(tmp_path, state) -> None:
    extra = {"camera_head.trunk.0.weight": torch.zeros(3), "track_head.feature_extractor.norm.weight": torch.ones(2)}
    path = save({**state, **extra}, tmp_path / "model.safetensors")
    assert_same_weights(build("vggt-tiny", checkpoint=path), state)


def test_unused_point_head_is_ignored_for_depth(tmp_path, state) -> None:
    path = save(state, tmp_path / "model.pt")
    teacher = build("vggt-tiny", checkpoint=path, targets=["depth"])
    assert not hasattr(teacher.model, "point_head")
    assert_same_weights(teacher, state)


def test_missing_key_is_named(tmp_path, state) -> None:
    partial = {key: value for key, value in state.items() if key != "aggregator.camera_token"}
    path = save(partial, tmp_path / "model.pt")
    with pytest.raises(CheckpointError, match=r"missing keys: 1 \(aggregator\.camera_token\)"):
        build("vggt-tiny", checkpoint=path)


def test_head_needed_by_the_targets_must_be_present(tmp_path, state) -> None:
    depth_only = {key: value for key, value in state.items() if not key.startswith("point_head.")}
    path = save(depth_only, tmp_path / "model.pt")
    build("vggt-tiny", checkpoint=path, targets=["depth"])
    with pytest.raises(CheckpointError, match=r"missing keys: \d+ \(point_head\."):
        build("vggt-tiny", checkpoint=path, targets=["min"])


def test_unexpected_key_is_an_error(tmp_path, state) -> None:
    path = save({**state, "aggregator.extra.weight": torch.zeros(2)}, tmp_path / "model.pt")
    with pytest.raises(
        CheckpointError, match=r"another architecture.*unexpected keys: 1 \(aggregator\.extra\.weight\)"
    ):
        build("vggt-tiny", checkpoint=path)


@pytest.mark.parametrize(
    ("overrides", "problem"),
    [({"encoder_depth": 4}, "unexpected keys"), ({"head_features": 8}, "shape mismatches")],
)
def test_other_architecture_is_refused(tmp_path, state, overrides, problem) -> None:
    path = save(state, tmp_path / "model.safetensors")
    with pytest.raises(CheckpointError, match=f"another architecture.*{problem}"):
        build("vggt-tiny", checkpoint=path, **overrides)


def test_not_a_state_dict(tmp_path) -> None:
    path = tmp_path / "model.pt"
    torch.save({"epoch": 3}, path)
    with pytest.raises(CheckpointError, match="state dict"):
        build("vggt-tiny", checkpoint=path)


def test_missing_local_path(tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match="does not exist"):
        build("vggt-tiny", checkpoint=tmp_path / "nothing" / "model.pt")
    with pytest.raises(CheckpointError, match=r"holds none of model\.safetensors, model\.pt"):
        build("vggt-tiny", checkpoint=tmp_path)


@pytest.fixture
def offline_hub(monkeypatch, tmp_path) -> None:
    """Offline Hub with an empty cache (conftest sets HF_HUB_OFFLINE; a developer's cache must not count)."""
    from huggingface_hub import constants

    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "hub"))


def test_hub_id_offline_says_how_to_fix(offline_hub) -> None:
    with pytest.raises(CheckpointError, match=r"offline.*download the checkpoint.*`hf download .*`.*--checkpoint PATH"):
        build("vggt-tiny", checkpoint="come-distill-tests/no-such-model")


def test_default_vggt_checkpoint_fails_fast_offline(offline_hub) -> None:
    """``vggt`` defaults to facebook/VGGT-1B; offline the error comes before the 1B network is built."""
    with pytest.raises(CheckpointError, match="facebook/VGGT-1B"):
        build("vggt", targets=["depth"])


def test_hub_id_from_local_cache_falls_back_to_model_pt(offline_hub, state) -> None:
    from huggingface_hub import constants

    repo = Path(constants.HF_HUB_CACHE) / "models--come-distill-tests--tiny"
    save(state, repo / "snapshots" / "0123abcd" / "model.pt")
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text("0123abcd")
    teacher = build("vggt-tiny", checkpoint="come-distill-tests/tiny", seed=1)
    assert teacher.checkpoint.path.name == "model.pt"
    assert_same_weights(teacher, state)
