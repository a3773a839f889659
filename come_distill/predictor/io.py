"""Predictor checkpoint I/O: every format a trained predictor is stored in, read and written in one place.

Read: a Lightning ``.ckpt`` (predictor parameters under ``predictor.`` in ``state_dict``, its arguments in
``hyper_parameters``), a Co-Me directory or its ``checkpoint.pth``, a ``.safetensors`` file written here (the
predictor arguments and run info in its metadata) and a ``save_pretrained`` folder (``model.safetensors`` +
``config.json``). Every format records the run info, the teacher and its checkpoint's sha256 included.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from come_distill.cache.format import SPLITS
from come_distill.predictor.model import (
    COME_EXTRA_KEYS,
    COME_LOSS_NAMES,
    COME_TARGETS,
    ConfidencePredictor,
    check_finite,
    come_files,
    read_come_config,
)

__all__ = [
    "HUB_INFO", "INFO_KEYS", "PREDICTOR_KEYS", "SCHEMA", "load_predictor", "load_pretrained", "load_safetensors",
    "save_pretrained", "save_safetensors",
]

PREDICTOR_KEYS = ("in_dim", "latent_dim", "mlp_ratio", "num_heads", "kernel_size", "num_registers")
"""ConfidencePredictor arguments, as Lightning hyper-parameters and safetensors metadata keys."""

INFO_KEYS = ("layer", "loss", "target", "image_size", "segment_length", "lr", "weight_decay", "max_steps",
             "backbone", "group", "teacher_sha256", "training_data", "steps")
"""Run information carried along with the weights (None where unknown): the teacher (``backbone``), the sha256
of its checkpoint file and the training data come from the training cache's manifest, ``steps`` is the
checkpoint's optimiser step."""

HUB_INFO = "come_distill"
"""Key of the run information in a ``save_pretrained`` folder's config.json."""

SCHEMA = "come-distill-predictor/1"
"""Value of the ``schema`` metadata key that marks a predictor safetensors file."""

def load_predictor(path: str | Path) -> tuple[ConfidencePredictor, dict[str, Any]]:
    """A float32 predictor and its info (``format`` + :data:`INFO_KEYS`) from any supported checkpoint."""
    path = Path(path)
    if path.suffix == ".safetensors":
        return load_safetensors(path)
    if (path / "model.safetensors").is_file():
        return load_pretrained(path)
    if path.is_dir() or (path.suffix == ".pth" and (path.parent / "config.json").is_file()):
        return _load_come(path)
    return _load_lightning(path)


def _load_lightning(path: Path) -> tuple[ConfidencePredictor, dict[str, Any]]:
    """Predictor and info from a Lightning checkpoint."""
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        raise ValueError(f"{path} is not a predictor checkpoint: torch.load (weights only) failed: {err}") from err
    if not (isinstance(ckpt, Mapping) and isinstance(ckpt.get("state_dict"), Mapping) and "hyper_parameters" in ckpt):
        raise ValueError(
            f"{path} is not a predictor checkpoint: expected a Lightning checkpoint with 'state_dict' and "
            "'hyper_parameters', a Co-Me directory (checkpoint.pth + config.json) or a .safetensors file"
        )
    hparams = ckpt["hyper_parameters"]
    if "in_dim" not in hparams:
        raise ValueError(f"{path} is not a predictor checkpoint: hyper_parameters has no 'in_dim'")
    state = {k.removeprefix("predictor."): v for k, v in ckpt["state_dict"].items() if k.startswith("predictor.")}
    kwargs = {k: hparams[k] for k in PREDICTOR_KEYS if k in hparams}
    model = ConfidencePredictor.from_state_dict(state, source=f"{path} ('predictor.*' of state_dict)", **kwargs)
    info = {k: hparams.get(k) for k in INFO_KEYS} | _teacher_of_cache(ckpt) | {"steps": ckpt.get("global_step")}
    if info["group"] is not None:
        info["group"] = list(info["group"])
    return model, {"format": "lightning", **info}


def _teacher_of_cache(ckpt: Mapping[str, Any]) -> dict[str, Any]:
    """Teacher checkpoint sha256 and training data from the manifest of the cache the run trained on, if readable."""
    cache = (ckpt.get("datamodule_hyper_parameters") or {}).get("cache_dir")
    try:
        manifest = json.loads((Path(cache) / "manifest.json").read_text())
    except (TypeError, OSError, ValueError):  # no cache recorded, moved, remote or not JSON: nothing known
        return {}
    source = manifest.get("source") or {}
    counts = source.get("counts") or {}
    return {
        "teacher_sha256": (manifest.get("backbone", {}).get("checkpoint") or {}).get("sha256"),
        "training_data": f"{source.get('dataset')} at {source.get('root')} ("
                         + ", ".join(f"{counts[split]} {split} segments" for split in SPLITS if split in counts) + ")",
    }


def _load_come(path: Path) -> tuple[ConfidencePredictor, dict[str, Any]]:
    """Predictor and info from a reference Co-Me checkpoint; names mapped back to the project's."""
    model = ConfidencePredictor.from_come(path)
    config = read_come_config(come_files(path)[1])
    losses = {v: k for k, v in COME_LOSS_NAMES.items()}
    targets = {v: k for k, v in COME_TARGETS.items()}
    block = config.get("inject_block_idx")
    info = {
        "format": "come",
        "layer": None if block is None else block + 1,
        "loss": losses.get(config.get("loss_function"), config.get("loss_function")),
        "target": targets.get(config.get("train_target")),
        "image_size": config.get("infer_size"),
        "segment_length": config.get("segment_length"),
        "lr": config.get("learning_rate"),
        "weight_decay": config.get("weight_decay"),
        "max_steps": config.get("num_step"),
        **{k: config.get(COME_EXTRA_KEYS[k]) for k in COME_EXTRA_KEYS},
    }
    return model, info


def save_pretrained(model: ConfidencePredictor, directory: str | Path, info: Mapping[str, Any],
                    iou_table: str | None = None) -> Path:
    """A Hugging Face Hub folder (``model.safetensors``, ``config.json`` with the run info, a model card)."""
    info = {k: info.get(k) for k in INFO_KEYS}
    model.save_pretrained(directory, config={**model.config, HUB_INFO: info},
                          model_card_kwargs={**info, "iou_table": iou_table})
    return Path(directory)


def load_pretrained(directory: str | Path) -> tuple[ConfidencePredictor, dict[str, Any]]:
    """Predictor and info from a :func:`save_pretrained` folder (local; ``from_pretrained`` for a Hub id)."""
    directory = Path(directory)
    config = read_come_config(directory / "config.json")
    missing = [k for k in PREDICTOR_KEYS if k not in config]
    if missing:
        raise ValueError(f"{directory / 'config.json'} is not a predictor's config: it lacks {missing}")
    model = ConfidencePredictor.from_pretrained(directory)
    check_finite(model.state_dict(), str(directory / "model.safetensors"))
    recorded = config.get(HUB_INFO) or {}
    return model.eval(), {"format": "hub", **{k: recorded.get(k) for k in INFO_KEYS}}


def save_safetensors(model: ConfidencePredictor, path: str | Path, info: Mapping[str, Any]) -> Path:
    """Write float32 weights with the predictor arguments and :data:`INFO_KEYS` as JSON metadata strings."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    metadata = {"schema": SCHEMA}
    metadata |= {k: json.dumps(model.config[k]) for k in PREDICTOR_KEYS}
    metadata |= {k: json.dumps(info.get(k)) for k in INFO_KEYS}
    tensors = {k: v.detach().to("cpu", torch.float32).contiguous() for k, v in model.state_dict().items()}
    save_file(tensors, str(path), metadata=metadata)
    return path


def load_safetensors(path: str | Path) -> tuple[ConfidencePredictor, dict[str, Any]]:
    """Predictor and info from a file written by :func:`save_safetensors`."""
    try:
        with safe_open(str(path), framework="pt") as f:
            metadata = f.metadata() or {}
            state = {k: f.get_tensor(k) for k in f.keys()}
    except SafetensorError as err:
        raise ValueError(f"{path} is not a predictor checkpoint: not a safetensors file ({err})") from err
    if metadata.get("schema") != SCHEMA:
        raise ValueError(f"{path} is not a predictor checkpoint: its metadata has no schema {SCHEMA!r}")
    missing = [k for k in PREDICTOR_KEYS if k not in metadata]
    if missing:
        raise ValueError(f"{path} is not a complete predictor checkpoint: its metadata lacks {missing}")
    kwargs = {k: json.loads(metadata[k]) for k in PREDICTOR_KEYS}
    model = ConfidencePredictor.from_state_dict(state, source=str(path), **kwargs)
    info = {"format": "safetensors", **{k: json.loads(metadata.get(k, "null")) for k in INFO_KEYS}}
    return model, info
