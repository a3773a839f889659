"""Seeds fixed by what a batch holds, so its random draws do not depend on workers, devices or restarts."""

from __future__ import annotations

import zlib

__all__ = ["batch_seed"]


def batch_seed(keys: list[str], salt: int) -> int:
    """A seed fixed by the batch's segment keys and `salt`: the same batch gets the same draws on resume."""
    return zlib.crc32("\n".join(keys).encode(), salt & 0xFFFFFFFF)
