"""The `come-cache/1` on-disk contract: field names, manifest I/O and checksums (DESIGN.md)."""

from __future__ import annotations

import hashlib
import json
import os
import tarfile
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

SCHEMA = "come-cache/1"
MANIFEST = "manifest.json"
FORMATS = {"wds": ".tar", "h5": ".h5"}
SPLITS = ("train", "val", "test")
TARGETS = ("depth", "point", "min")
FEATURE_DTYPES = ("float16", "float32", "int8")

# Manifest fields that describe what the cache holds; a resumed build must match them all.
SETTINGS_KEYS = (
    "backbone",
    "layers",
    "feature_dim",
    "patch_size",
    "image_size",
    "grid",
    "targets",
    "feature_dtype",
    "segment_length",
    "frame_step",
    "format",
    "source",
)


class CacheError(ValueError):
    """A cache directory that cannot be used as asked (missing, wrong schema, lacking a field)."""


class CorruptShardError(CacheError):
    """A shard whose size or sha256 differs from the manifest."""


def feature_field(layer: int) -> str:
    """Sample field holding the patch features of encoder layer `layer` (1-based)."""
    return f"l{layer}"


def scale_field(layer: int) -> str:
    """Sample field holding the float16 per-token scales of an int8 feature field `l{layer}`."""
    return f"l{layer}_scale"


def quantize_int8(features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Symmetric per-token quantisation of [..., C] features: int8 `round(x / s)` and float16 `s = absmax / 127` [..., 1].

    The error of a value is at most half its token's scale, plus the float16 rounding of the scale
    (relative 2**-11, on the token's largest values). An all-zero token gets scale 0 and zeros.
    """
    absmax = np.abs(features).max(axis=-1, keepdims=True).astype(np.float32)
    scale = (absmax / 127).astype(np.float16)
    inverse = np.divide(1, scale, out=np.zeros(scale.shape, np.float32), where=scale > 0, dtype=np.float32)
    scaled = np.multiply(features, inverse, dtype=np.float32)
    np.clip(np.rint(scaled, out=scaled), -127, 127, out=scaled)
    return scaled.astype(np.int8), scale


def confidence_field(target: str) -> str:
    """Sample field holding the patch-pooled confidence of `target`."""
    return f"{target}_conf"


def shard_name(split: str, index: int, fmt: str, rank: int | None = None) -> str:
    """`train-000000.tar`; with a rank (distributed builds) `train-r003-000000.tar`."""
    rank_part = "" if rank is None else f"r{rank:03d}-"
    return f"{split}-{rank_part}{index:06d}{FORMATS[fmt]}"


def sha256_file(path: Path, chunk: int = 1 << 22) -> str:
    """Hex sha256 of a file, streamed."""
    with open(path, "rb") as f:
        return sha256_stream(f, chunk)[1]


def sha256_stream(f: Any, chunk: int = 1 << 22) -> tuple[int, str]:
    """Byte count and hex sha256 of what is left in a binary file object, read in chunks."""
    digest, size = hashlib.sha256(), 0
    while block := f.read(chunk):
        digest.update(block)
        size += len(block)
    return size, digest.hexdigest()


def write_json_atomic(path: Path, data: Any) -> None:
    """Write JSON to a temporary file in the same directory, fsync, then rename over `path`."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=2, sort_keys=True)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def read_manifest(root: Path, name: str = MANIFEST) -> dict[str, Any]:
    """Load and schema-check a manifest; errors say what is wrong and what to do."""
    root = Path(root)
    if not root.is_dir():
        raise CacheError(f"cache directory {root} does not exist; build one with `come-cache ... --out {root}`")
    path = root / name
    if not path.is_file():
        raise CacheError(
            f"{root} has no {name}: it is not a come-distill cache, or its build has not finished a shard yet"
        )
    return parse_manifest(path.read_text(), str(path))


def parse_manifest(text: str, where: str) -> dict[str, Any]:
    """A manifest's JSON text, schema-checked; `where` names the file in the errors."""
    try:
        manifest = json.loads(text)
    except json.JSONDecodeError as err:
        raise CacheError(f"{where} is not valid JSON ({err}); rebuild the cache or restore the file") from err
    schema = manifest.get("schema") if isinstance(manifest, dict) else None
    if schema != SCHEMA:
        raise CacheError(
            f"{where} has schema {schema!r}, this version reads {SCHEMA!r}; rebuild the cache with this version"
        )
    return manifest


def member_offsets(path: Path) -> list[dict[str, list[int]]]:
    """Per sample of a finished tar shard, in order, `{member suffix: [data offset, size]}` (headers read only).

    The manifest keeps these so that a reader of a remote shard fetches a sample's members as byte ranges.
    """
    samples: list[dict[str, list[int]]] = []
    last = None
    with tarfile.open(path, mode="r:") as tar:
        for member in tar:
            key, suffix = member.name.split(".", 1)
            if key != last:
                samples.append({})
                last = key
            samples[-1][suffix] = [member.offset_data, member.size]
    return samples


def settings_of(manifest: dict[str, Any]) -> dict[str, Any]:
    """The part of a manifest that a resumed build must reproduce exactly."""
    return {key: manifest.get(key) for key in SETTINGS_KEYS}


def settings_diff(old: dict[str, Any], new: dict[str, Any], prefix: str = "") -> list[str]:
    """Human-readable list of the settings that differ, descending into nested dicts."""
    diffs = []
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key), new.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            diffs += settings_diff(a, b, f"{prefix}{key}.")
        elif a != b:
            diffs.append(f"{prefix}{key}: cache has {a!r}, this run asks for {b!r}")
    return diffs
