"""Caches behind a URL (s3://, gs://, http(s)://, anything fsspec opens): filesystems, byte ranges, checksums.

A plain path (or `file://`) never comes here: local caches keep their `open` + `os.preadv` reads.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from come_distill.cache.format import MANIFEST, CacheError, read_manifest
from come_distill.common.hashing import stream_sha256

# The package that gives fsspec each common scheme, for the error when it is missing.
_BACKENDS = {
    "s3": "s3fs", "s3a": "s3fs", "gs": "gcsfs", "gcs": "gcsfs", "http": "aiohttp", "https": "aiohttp",
    "az": "adlfs", "abfs": "adlfs", "abfss": "adlfs", "hf": "huggingface_hub", "sftp": "paramiko",
    "ssh": "paramiko", "hdfs": "pyarrow", "webdav": "webdav4",
}


def is_url(location: object) -> bool:
    """True for `scheme://...` with a scheme other than `file` (those are read through fsspec)."""
    text = str(location)
    return "://" in text and not text.startswith("file://")


def filesystem(url: str) -> tuple[Any, str]:
    """The fsspec filesystem of `url` and the path inside it; a missing backend names the package to install."""
    import fsspec

    scheme = url.split("://", 1)[0].lower()
    try:
        return fsspec.core.url_to_fs(url)
    except ImportError as err:
        package = _BACKENDS.get(scheme, "the fsspec backend of this scheme")
        raise CacheError(
            f"reading {url} needs fsspec's {scheme}:// backend, which is not installed: pip install {package} "
            f"({err})"
        ) from err
    except ValueError as err:  # fsspec: "Protocol not known"
        raise CacheError(f"{url}: fsspec does not know the scheme {scheme}:// ({err}); use a path or a URL") from err


def join(root: str, name: str) -> str:
    """`root/name` for a filesystem path or URL."""
    return f"{root.rstrip('/')}/{name}"


def unreachable(url: str, err: Exception, action: str = "read") -> CacheError:
    """The error for a cache URL that cannot be read or written (server down, no such bucket, no permission)."""
    return CacheError(
        f"cannot {action} {url}: {type(err).__name__}: {err}. Check that the server or bucket is reachable from "
        "here and its credentials are set (fsspec's usual environment variables), or copy the cache locally"
    )


class Remote:
    """The fsspec filesystem of a cache URL, made afresh in each process (fsspec's async ones are not fork-safe).

    `root` is the cache's path inside the filesystem; the methods turn backend errors into `CacheError`s.
    """

    def __init__(self, url: str) -> None:
        self.url = url
        self._fs, self.root = filesystem(url)
        self._pid = os.getpid()

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_fs": None, "_pid": None}

    @property
    def fs(self) -> Any:
        """This process's filesystem object."""
        if self._pid != os.getpid():
            self._fs, _ = filesystem(self.url)
            self._pid = os.getpid()
        return self._fs

    def cat(self, path: str) -> bytes:
        """The whole file at `path` (a manifest); FileNotFoundError when there is none."""
        try:
            return self.fs.cat_file(path)
        except FileNotFoundError:
            raise
        except Exception as err:  # backends raise their own types (aiohttp, botocore, ...)
            raise unreachable(path, err) from err

    def ranges(self, path: str, spans: list[tuple[int, int]]) -> list[bytes]:
        """The bytes `[start, end)` of each span of one file, fetched together (`cat_ranges`); short reads fail."""
        if not spans:
            return []
        try:
            parts = self.fs.cat_ranges([path] * len(spans), [a for a, _ in spans], [b for _, b in spans])
        except Exception as err:
            raise unreachable(path, err) from err
        for part, (start, end) in zip(parts, spans):
            if isinstance(part, Exception):
                raise unreachable(path, part)
            if len(part) != end - start:
                raise CacheError(
                    f"{path} returned {len(part)} bytes for the range [{start}, {end}); the shard is shorter than "
                    "the manifest says, or the server ignores Range requests"
                )
        return parts

    def size_and_sha256(self, path: str, chunk: int = 1 << 22) -> tuple[int, str] | None:
        """Byte size and hex sha256 of a remote file, streamed once; None when it does not exist."""
        try:
            with self.fs.open(path, "rb", block_size=chunk, cache_type="none") as f:
                return stream_sha256(f, chunk)
        except FileNotFoundError:
            return None
        except Exception as err:
            raise unreachable(path, err) from err

    def open(self, path: str) -> Any:
        """A seekable binary file object (for HDF5 shards and tar shards without member offsets)."""
        try:
            return self.fs.open(path, "rb")
        except Exception as err:
            raise unreachable(path, err) from err


def upload_cache(local: Path | str, url: str) -> tuple[int, int]:
    """Upload a finished local cache to `url`: its shards first, `manifest.json` last; `(uploaded, already there)`.

    A shard already at `url` with the manifest's size is not sent again, so an interrupted upload resumes.
    Readers never see a manifest listing a shard that is not there yet (object stores cannot rename).
    """
    local = Path(local)
    manifest = read_manifest(local)
    target = Remote(url)
    sent = kept = 0
    for split in manifest["splits"].values():
        for shard in split["shards"]:
            where = join(target.root, shard["name"])
            try:
                present = target.fs.exists(where) and target.fs.size(where) == shard["bytes"]
                if not present:
                    target.fs.put_file(str(local / shard["name"]), where)
            except Exception as err:
                raise unreachable(where, err, "write") from err
            sent, kept = sent + (not present), kept + present
    try:
        target.fs.put_file(str(local / MANIFEST), join(target.root, MANIFEST))
    except Exception as err:
        raise unreachable(join(target.root, MANIFEST), err, "write") from err
    return sent, kept
