"""One sha256 of files for every stage: cache shards and teacher checkpoints are checked the same way."""

from __future__ import annotations

import hashlib
import os
from typing import BinaryIO

__all__ = ["file_sha256", "stream_sha256"]

CHUNK = 1 << 22
"""Bytes read at a time (4 MiB: large enough to keep the disk streaming, small enough to stay in cache)."""


def stream_sha256(f: BinaryIO, chunk: int = CHUNK) -> tuple[int, str]:
    """Byte count and hex sha256 of what is left in a binary file object, read in chunks."""
    digest, size = hashlib.sha256(), 0
    while block := f.read(chunk):
        digest.update(block)
        size += len(block)
    return size, digest.hexdigest()


def file_sha256(path: str | os.PathLike[str], chunk: int = CHUNK) -> str:
    """Hex sha256 of a file, streamed."""
    with open(path, "rb") as f:
        return stream_sha256(f, chunk)[1]
