"""What a trained predictor is and where its features came from: one typed record for every stage.

:class:`Provenance` names the features' origin (the teacher preset, its network config, its weights and the
cache); :class:`PredictorRecord` adds what the predictor reads (layer, target, image size, ...) and how it was
trained. The record is written once, at training time (the LightningModule's hyper-parameters), carried by
every export, and compared by :func:`check_match` wherever two artefacts meet (a checkpoint and a cache, a
predictor and a teacher, an evaluation cache and the online teacher, a finished sweep run and its cache).
A field an older file lacks is None: a comparison against it says so instead of passing silently.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from come_distill.common.errors import UsageError
from come_distill.sources.datasets import SPLITS

if TYPE_CHECKING:  # only their types: the record is read by stages that need neither loaded
    from come_distill.backbones import Teacher
    from come_distill.cache.reader import Cache

__all__ = [
    "FIELD_LABELS", "INFO_KEYS", "TEACHER_FIELDS", "Comparison", "PredictorRecord", "Provenance", "cache_identity",
    "check_match", "check_teacher", "compare", "config_identity", "seeded_identity", "with_teacher",
]

INFO_KEYS = ("layer", "loss", "target", "image_size", "segment_length", "lr", "weight_decay", "max_steps",
             "backbone", "group", "teacher_sha256", "training_data", "steps", "teacher_config", "training_cache")
"""The record as the flat run information of an export (safetensors metadata, a Hub config, a TorchScript or ONNX
file's metadata): ``backbone`` is the teacher preset, ``teacher_sha256`` its weights file's sha256 (seeded
weights: their ``seeded_identity``),
``teacher_config`` the sha256 of its network config, ``training_data`` and ``training_cache`` the training
cache's description and identity, ``steps`` the checkpoint's optimiser step (None where unknown)."""

TEACHER_FIELDS = ("teacher", "teacher_config", "teacher_sha256")
"""What says which teacher produced features: preset name, network config, weights."""

FIELD_LABELS = {"teacher": "teacher", "teacher_config": "teacher network config",
                "teacher_sha256": "teacher weights sha256", "cache": "training cache", "feature_dim": "feature dim",
                "layer": "layer", "target": "target", "image_size": "image size"}
"""The comparable fields and how messages name them."""

_HASH_SHOWN = 12
"""Hex digits of a sha256 shown in messages."""


def _sha256(data: Any) -> str:
    return hashlib.sha256(json.dumps(data, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def config_identity(config: Mapping[str, Any] | None) -> str | None:
    """sha256 of a teacher's network config as canonical JSON (None when no config is recorded)."""
    return None if config is None else _sha256(config)


def cache_identity(cache: Cache) -> str:
    """sha256 of a cache's manifest settings and its shards' sha256s: a rebuilt cache at the same path differs."""
    shards = {split: [s.sha256 for s in cache.shards(split)] for split in sorted(cache.manifest["splits"])}
    return _sha256({"settings": cache.settings.to_json(), "shards": shards})


def seeded_identity(seed: int, config: Mapping[str, Any] | None) -> str:
    """The weights identity of a teacher seeded with ``seed`` (no checkpoint): sha256 of the seed and the network
    config, which draw the same weights every time (with the same code), compared as a weights file's sha256."""
    return _sha256({"seeded weights": seed, "config": config})


def _teacher_fields(backbone: Mapping[str, Any]) -> dict[str, Any]:
    """Preset name, config identity and weights identity of a teacher description (``Teacher.describe``): its
    weights file's sha256, or for seeded weights their :func:`seeded_identity` (None where neither is recorded)."""
    checkpoint, seed = backbone.get("checkpoint"), backbone.get("seed")
    weights = checkpoint.get("sha256") if isinstance(checkpoint, Mapping) else None
    if weights is None and isinstance(seed, int):
        weights = seeded_identity(seed, backbone.get("config"))
    return {"teacher": backbone.get("name"), "teacher_config": config_identity(backbone.get("config")),
            "teacher_sha256": weights}


def _data_of(source: Mapping[str, Any]) -> str:
    """`tartanair_v1 at /data (40 train segments, 4 val segments)`: a cache's source as a model card shows it."""
    counts = source.get("counts") or {}
    return (f"{source.get('dataset')} at {source.get('root')} ("
            + ", ".join(f"{counts[split]} {split} segments" for split in SPLITS if split in counts) + ")")


@dataclass(frozen=True)
class Provenance:
    """Where features come from: teacher preset, sha256 of its network config and of its weights file (seeded
    weights: :func:`seeded_identity`; None: not recorded), the identity of the cache they were read from and that
    cache's data, described."""

    teacher: str | None = None
    teacher_config: str | None = None
    teacher_sha256: str | None = None
    cache: str | None = None
    data: str | None = None

    @classmethod
    def of_teacher(cls, teacher: Teacher, data: str | None = None) -> Provenance:
        """A teacher's own provenance (no cache: features computed now)."""
        return cls(**_teacher_fields(teacher.describe()), data=data)

    @classmethod
    def of_cache(cls, cache: Cache) -> Provenance:
        """The provenance of a cache's features, from its manifest (read by `cache.reader`)."""
        source = cache.settings.source if isinstance(cache.settings.source, Mapping) else {}
        return cls(**_teacher_fields(cache.backbone or {}), cache=cache_identity(cache), data=_data_of(source))

    @classmethod
    def from_json(cls, data: Any) -> Provenance:
        """Inverse of :meth:`to_json`; anything but a mapping (an old file's missing record) is all unknown."""
        if not isinstance(data, Mapping):
            return cls()
        return cls(**{f.name: data.get(f.name) for f in dataclasses.fields(cls)})

    def to_json(self) -> dict[str, str | None]:
        """JSON-able form, as the LightningModule's ``provenance`` hyper-parameter holds it."""
        return dataclasses.asdict(self)


def _pair(value: Any) -> tuple[int, int] | None:
    return None if value is None else (int(value[0]), int(value[1]))


@dataclass(frozen=True)
class PredictorRecord:
    """A predictor's record: its provenance, the features it reads and how it was trained (None where unknown).

    ``layer`` is 1-based (the output of that encoder block); ``feature_dim`` the width it reads; ``steps`` the
    optimiser steps it was trained for; ``format`` the file format it was read from (not part of the record).
    """

    provenance: Provenance = field(default_factory=Provenance)
    layer: int | None = None
    target: str | None = None
    image_size: tuple[int, int] | None = None
    group: tuple[int, int] | None = None
    feature_dim: int | None = None
    segment_length: int | None = None
    loss: str | None = None
    lr: float | None = None
    weight_decay: float | None = None
    max_steps: int | None = None
    steps: int | None = None
    format: str | None = None

    def __post_init__(self) -> None:
        for name in ("image_size", "group"):
            object.__setattr__(self, name, _pair(getattr(self, name)))

    def value(self, name: str) -> Any:
        """A comparable field (:data:`FIELD_LABELS`), the provenance's included."""
        return getattr(self.provenance, name) if name in Provenance.__dataclass_fields__ else getattr(self, name)

    @classmethod
    def from_hparams(cls, hparams: Mapping[str, Any], steps: int | None = None,
                     fmt: str | None = None) -> PredictorRecord:
        """The record a LightningModule's hyper-parameters hold (an older checkpoint's: provenance unknown but
        for its ``backbone``)."""
        provenance = Provenance.from_json(hparams.get("provenance"))
        if provenance.teacher is None and hparams.get("backbone") is not None:
            provenance = dataclasses.replace(provenance, teacher=hparams["backbone"])
        return cls(provenance=provenance, feature_dim=hparams.get("in_dim"), steps=steps, format=fmt,
                   **{k: hparams.get(k) for k in ("layer", "target", "image_size", "group", "segment_length", "loss",
                                                  "lr", "weight_decay", "max_steps")})

    @classmethod
    def of_teacher(cls, teacher: Teacher) -> PredictorRecord:
        """What a teacher's own features are: its provenance and their width (what a predictor for it records)."""
        return cls(Provenance.of_teacher(teacher), feature_dim=teacher.feature_dim)

    @classmethod
    def from_info(cls, info: Mapping[str, Any], feature_dim: int | None = None,
                  fmt: str | None = None) -> PredictorRecord:
        """Inverse of :meth:`to_info` (keys an older file lacks are None)."""
        provenance = Provenance(teacher=info.get("backbone"), teacher_config=info.get("teacher_config"),
                                teacher_sha256=info.get("teacher_sha256"), cache=info.get("training_cache"),
                                data=info.get("training_data"))
        return cls(provenance=provenance, feature_dim=feature_dim, format=fmt,
                   **{k: info.get(k) for k in ("layer", "target", "image_size", "group", "segment_length", "loss",
                                               "lr", "weight_decay", "max_steps", "steps")})

    def to_info(self) -> dict[str, Any]:
        """The flat run information (:data:`INFO_KEYS`, JSON-able: pairs as lists) that exports carry."""
        p = self.provenance
        flat = {**{k: getattr(self, k) for k in ("layer", "loss", "target", "image_size", "segment_length", "lr",
                                                 "weight_decay", "max_steps", "group", "steps")},
                "backbone": p.teacher, "teacher_sha256": p.teacher_sha256, "training_data": p.data,
                "teacher_config": p.teacher_config, "training_cache": p.cache}
        return {k: list(flat[k]) if isinstance(flat[k], tuple) else flat[k] for k in INFO_KEYS}


@dataclass(frozen=True)
class Comparison:
    """What :func:`compare` found: the fields that differ (name, recorded, actual), and those a side does not record
    (name, which side lacks it: 0, 1 or None for both)."""

    differ: tuple[tuple[str, Any, Any], ...]
    unknown: tuple[tuple[str, int | None], ...]

    def describe(self, names: tuple[str, str]) -> list[str]:
        """`layer: checkpoint 4, cache 6` per differing field, sha256s shortened."""
        return [f"{FIELD_LABELS[k]}: {names[0]} {_shown(a)}, {names[1]} {_shown(b)}" for k, a, b in self.differ]

    def warn_unknown(self, context: str, names: tuple[str, str]) -> None:
        """Say which fields could not be compared (a file written before they were recorded, seeded weights)."""
        by = {0: f"not recorded by the {names[0]}", 1: f"not recorded by the {names[1]}",
              None: f"recorded by neither the {names[0]} nor the {names[1]}"}
        missing = {side: [FIELD_LABELS[k] for k, s in self.unknown if s == side] for side in by}
        said = "; ".join(f"{', '.join(labels)} {by[side]}" for side, labels in missing.items() if labels)
        if said:
            warnings.warn(f"{context}: not checked: {said}", stacklevel=3)


def _shown(value: Any) -> str:
    if isinstance(value, str) and len(value) == 64 and all(c in "0123456789abcdef" for c in value):
        return repr(value[:_HASH_SHOWN] + "...")
    return repr(list(value) if isinstance(value, tuple) else value)


def compare(recorded: PredictorRecord, actual: PredictorRecord, fields: Sequence[str]) -> Comparison:
    """The fields of ``fields`` where both records know a value and they differ, and those either one lacks."""
    differ, unknown = [], []
    for name in fields:
        a, b = recorded.value(name), actual.value(name)
        if a is None or b is None:
            unknown.append((name, None if a is None and b is None else int(a is not None)))
        elif a != b:
            differ.append((name, a, b))
    return Comparison(tuple(differ), tuple(unknown))


def check_match(recorded: PredictorRecord, actual: PredictorRecord, fields: Sequence[str], *, subject: str,
                context: str, names: tuple[str, str], fix: str, allow: str | None = None) -> Comparison:
    """Refuse (a one-line :class:`UsageError`) when ``recorded`` and ``actual`` differ in ``fields``; warn about
    the fields that cannot be checked because a side does not record them.

    ``subject`` opens the refusal (`the predictor P was trained on another teacher than vggt`), ``context`` the
    warning (`the predictor P with the teacher vggt`), ``names`` name the two sides, ``fix`` says what to do.
    ``allow``, the override flag the user passed (e.g. ``--allow-teacher-mismatch``), turns the refusal into a
    warning, except for a feature dim: no predictor reads features of another width.
    """
    found = compare(recorded, actual, fields)
    found.warn_unknown(context, names)
    if not found.differ:
        return found
    text = f"{subject} ({'; '.join(found.describe(names))})"
    if allow is None or any(k == "feature_dim" for k, _, _ in found.differ):
        raise UsageError(f"{text}: {fix}")
    warnings.warn(f"{text}; going on as {allow} asks", stacklevel=2)
    return found


def check_teacher(record: PredictorRecord, teacher: Teacher, predictor: str, flag: str | None = None,
                  allow: bool = False) -> Comparison:
    """Refuse a predictor (``predictor`` names it) trained on another teacher than ``teacher``: another preset,
    network config or weights. ``flag`` is the command's override option; ``allow``: the user passed it."""
    hint = f", or pass {flag} to use it with this teacher on purpose" if flag else ""
    return check_match(
        record, PredictorRecord.of_teacher(teacher), TEACHER_FIELDS,
        subject=f"the predictor {predictor} was trained on another teacher than {teacher.name}",
        context=f"the predictor {predictor} with the teacher {teacher.name}", names=("predictor", "teacher"), fix=f"pass the teacher it was trained on (--model, --checkpoint){hint}",
        allow=flag if allow else None,
    )


def with_teacher(record: PredictorRecord, teacher: Teacher, predictor: str) -> PredictorRecord:
    """``record`` with the fields of ``teacher``'s provenance it does not record filled in: for a file written
    without them (the released Co-Me checkpoints, older exports), whose teacher its user knows. Refused where the
    record names another teacher, network config, weights or feature width: nothing is overwritten."""
    actual = PredictorRecord.of_teacher(teacher)
    found = compare(record, actual, (*TEACHER_FIELDS, "feature_dim"))
    if found.differ:
        raise UsageError(f"the predictor {predictor} records another teacher than {teacher.name} "
                         f"({'; '.join(found.describe(('predictor', 'teacher')))}); nothing was written")
    filled = {k: v for k, v in record.provenance.to_json().items() if v is not None}
    return dataclasses.replace(record, provenance=Provenance(**{**actual.provenance.to_json(), **filled}),
                               feature_dim=record.feature_dim or actual.feature_dim)
