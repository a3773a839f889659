"""Presets whose weights were trained in this project and ship inside the package."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from come_distill.backbones.registry import register_teacher
from come_distill.backbones.vggt import VGGT_TINY, VGGTConfig, VGGTTeacher

__all__ = ["VGGT_TINY_SYNTHETIC_CHECKPOINT", "vggt_tiny_synthetic"]

#: Weights of ``vggt-tiny-synthetic`` (depth head only), made by ``data_prep/train_tiny_teacher.py``;
#: the model card is ``checkpoints/README.md`` at the repository root.
VGGT_TINY_SYNTHETIC_CHECKPOINT = Path(__file__).resolve().parents[1] / "checkpoints" / "vggt-tiny-synthetic.safetensors"


@register_teacher("vggt-tiny-synthetic")
def vggt_tiny_synthetic(
    checkpoint: str | os.PathLike[str] | None = None, *, targets: Sequence[str] | None = None, **overrides: Any
) -> VGGTTeacher:
    """``vggt-tiny`` trained on generated scenes, target ``depth`` only; the shipped weights unless ``checkpoint``."""
    targets = ("depth",) if targets is None else (targets,) if isinstance(targets, str) else tuple(targets)
    if set(targets) != {"depth"}:
        raise ValueError(
            f"vggt-tiny-synthetic has a trained depth head only; valid targets: depth (got {list(targets)})"
        )
    config = VGGTConfig(**{**VGGT_TINY, **overrides})
    return VGGTTeacher.build("vggt-tiny-synthetic", config, checkpoint or VGGT_TINY_SYNTHETIC_CHECKPOINT, targets)
