"""Frozen teacher backbones: patch features of an encoder layer plus per-pixel confidence.

Usage::

    from come_distill.backbones import build
    teacher = build("vggt", checkpoint="facebook/VGGT-1B")      # or a local model.safetensors / model.pt
    out = teacher(images, layers=[15], targets=["depth"])       # images [B, S, 3, H, W] in [0, 1]
    out.features[15]          # [B, S, h, w, C] patch tokens after encoder block 15
    out.confidence["depth"]   # [B, S, H, W] per-pixel confidence

Presets: :func:`available` (``vggt``, ``vggt-tiny``, ``pi3``, ``pi3-tiny``, ``mapanything``,
``mapanything-tiny``, ``da3``, ``da3-large``, ``da3-tiny``). Other models plug in through :class:`GenericTeacher`.
"""

from come_distill.backbones import presets_trained  # noqa: F401  (registers vggt-tiny-synthetic)
from come_distill.backbones.checkpoint import CheckpointError, CheckpointInfo, load_checkpoint
from come_distill.backbones.da3 import DA3, DA3Config, DA3Teacher
from come_distill.backbones.generic import GenericTeacher
from come_distill.backbones.mapanything import MapAnything, MapAnythingConfig, MapAnythingTeacher
from come_distill.backbones.pi3 import Pi3, Pi3Config, Pi3Teacher
from come_distill.backbones.registry import available, build, register_teacher
from come_distill.backbones.teacher import Teacher, TeacherOutput
from come_distill.backbones.vggt import VGGT, VGGTConfig, VGGTTeacher

__all__ = [
    "DA3",
    "VGGT",
    "CheckpointError",
    "CheckpointInfo",
    "DA3Config",
    "DA3Teacher",
    "GenericTeacher",
    "MapAnything",
    "MapAnythingConfig",
    "MapAnythingTeacher",
    "Pi3",
    "Pi3Config",
    "Pi3Teacher",
    "Teacher",
    "TeacherOutput",
    "VGGTConfig",
    "VGGTTeacher",
    "available",
    "build",
    "load_checkpoint",
    "register_teacher",
]
