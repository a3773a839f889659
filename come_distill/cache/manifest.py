"""The manifest of a cache: its file (read, parsed, written atomically) and a build's manifest, resumed.

A build keeps its own manifest (`BuildManifest`): `manifest.json`, or one per rank of a distributed
build (`manifest.rankNNN.json`, merged into `manifest.json` by `merge_rank_manifests` after each
shard). Opening one resumes it: other settings are refused, missing or damaged shards unlisted, and the
files of an interrupted run removed, but only files named as this build's own shards.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

from come_distill.cache.formats import ANY_RANK, shard_pattern
from come_distill.cache.lock import BUILD_LOCK, manifest_lock
from come_distill.cache.schema import SCHEMA, CacheError, CacheSettings
from come_distill.common.files import write_atomic
from come_distill.common.hashing import file_sha256
from come_distill.common.paths import check_name, inside

__all__ = [
    "MANIFEST", "RESUME_SHA256_BYTES", "BuildManifest", "CacheSettingsError", "check_build_folder",
    "merge_rank_manifests", "parse_manifest", "read_manifest", "shard_entries", "write_json_atomic",
]

MANIFEST = "manifest.json"

RESUME_SHA256_BYTES = 1 << 30
"""A resume checks the sha256 of every listed shard while they total at most this many bytes."""


class CacheSettingsError(CacheError):
    """An existing cache was built with other settings than this run."""


def write_json_atomic(path: Path, data: Any) -> None:
    """The manifest's JSON written whole (`common.files.write_atomic`, synced: it marks the shards finished)."""
    write_atomic(path, json.dumps(data, indent=2, sort_keys=True) + "\n", sync=True)


def read_manifest(root: Path, name: str = MANIFEST) -> dict[str, Any]:
    """Load and schema-check a manifest; errors say what is wrong and what to do."""
    root = Path(root)
    if not root.is_dir():
        raise CacheError(f"cache directory {root} does not exist; build one with `come-cache ... --out {root}`")
    path = inside(root, name, "manifest", root)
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
    for entry in shard_entries(manifest, where):
        check_name(entry["name"], "shard", where)
    return manifest


def shard_entries(manifest: dict[str, Any], where: str) -> list[dict[str, Any]]:
    """Every split's shard entries, each checked to hold a name, sizes and a sha256 of the right types.

    A hand-edited manifest is refused here, where it is parsed, before anything it names is touched.
    """
    splits = manifest.get("splits")
    if not isinstance(splits, dict) or not all(isinstance(c, dict) and isinstance(c.get("shards"), list)
                                               for c in splits.values()):
        raise CacheError(f"{where} has no valid split list (`splits: {{split: {{shards: [...]}}}}`); "
                         "rebuild the cache or restore the file")
    entries = [entry for content in splits.values() for entry in content["shards"]]
    names: set[str] = set()
    for entry in entries:
        kinds = {"name": str, "samples": int, "bytes": int, "sha256": str}
        wrong = [k for k, kind in kinds.items() if not isinstance(entry, dict) or not isinstance(entry.get(k), kind)]
        if wrong:
            raise CacheError(f"{where} lists a shard entry without a valid {', '.join(wrong)} ({entry!r:.120}); "
                             "rebuild the cache or restore the file")
        if entry["name"] in names:  # its samples would be read twice
            raise CacheError(f"{where} lists shard {entry['name']!r} twice; rebuild the cache or restore the file")
        names.add(entry["name"])
    return entries




class BuildManifest:
    """The manifest a build keeps in `root` for `settings`: started, or loaded to resume, published on demand.

    Loading refuses a cache of other settings (`CacheSettingsError`) and a manifest that lists a file this
    build never writes; a listed shard that is missing or damaged is unlisted (`repaired` says which and
    why), so its segments count as not done; temporary and unlisted shard files of an interrupted run of
    this rank are removed. `done` holds the keys in the finished shards of every rank.
    """

    def __init__(self, root: Path, settings: CacheSettings, rank: int = 0, world_size: int = 1,
                 tool_version: str = "") -> None:
        self.root, self.settings = root, settings
        self.fmt = settings.format
        self.rank, self.world_size = rank, world_size
        self.name = MANIFEST if world_size == 1 else f"manifest.rank{rank:03d}.json"
        self._state = self._load_or_start(tool_version)
        self.repaired: list[str] = self._drop_bad_shards()
        self.done: set[str] = self._keys_in_all_manifests()
        self._remove_leftovers()

    @property
    def path(self) -> Path:
        """This build's own manifest file."""
        return self.root / self.name

    def shards(self, split: str) -> list[dict[str, Any]]:
        """The finished shards of `split` this build lists (empty before its first)."""
        return self._state["splits"].get(split, {"shards": []})["shards"]

    def count(self) -> int:
        """How many finished shards this build lists."""
        return sum(len(s["shards"]) for s in self._state["splits"].values())

    def add(self, split: str, entry: dict[str, Any]) -> None:
        """List a finished shard of `split` (published with the next `publish`)."""
        self._state["splits"].setdefault(split, {"shards": []})["shards"].append(entry)

    def remove(self, split: str, entry: dict[str, Any]) -> None:
        """Unlist a shard that `add` listed."""
        self._state["splits"][split]["shards"].remove(entry)

    def skip(self, key: str, reason: str) -> None:
        """Record a segment that could not be cached, with the reason; published with the next shard."""
        skipped = self._state["skipped"]
        if all(s["key"] != key for s in skipped):
            skipped.append({"key": key, "reason": reason})

    def publish(self, complete: bool | None = None) -> None:
        """Write the manifest atomically (merging the ranks' in a distributed build); `complete` marks it done."""
        if complete is not None:
            self._state["complete"] = complete
        try:
            write_json_atomic(self.path, self._state)
            if self.world_size > 1:
                merge_rank_manifests(self.root)
        except OSError:
            self._state["complete"] = False  # what is on disk may not be
            raise

    def _load_or_start(self, tool_version: str) -> dict[str, Any]:
        merged = self.root / MANIFEST
        if merged.is_file():
            diffs = CacheSettings.from_json(read_manifest(self.root)).diff(self.settings)
            if diffs:
                raise CacheSettingsError(
                    f"{self.root} already holds a cache built with other settings:\n  - "
                    + "\n  - ".join(diffs)
                    + "\nRe-run with the same settings to resume it, or choose another --out directory."
                )
        if self.path.is_file():
            state = read_manifest(self.root, self.name)
            rank = ANY_RANK if self.world_size == 1 else f"r{self.rank:03d}-"
            _check_own_shards(state, self.root, self.path, self.fmt, rank)
        else:
            state = {**self.settings.to_json(), "schema": SCHEMA, "splits": {}, "skipped": [], "complete": False}
            if self.world_size > 1:
                state.update(rank=self.rank, world_size=self.world_size)
        state["tool_version"] = tool_version
        return state

    def _drop_bad_shards(self) -> list[str]:
        """Unlist this rank's shards that are missing or damaged, so that their segments are written again.

        Every listed shard must exist with its recorded size; its sha256 is checked too while the listed
        shards total at most `RESUME_SHA256_BYTES` (above that, `come-cache --verify` checks the digests).
        Returns a line per shard dropped, saying why.
        """
        shards = [s for split in self._state["splits"].values() for s in split["shards"]]
        hash_them = sum(s["bytes"] for s in shards) <= RESUME_SHA256_BYTES
        repaired = []
        for split in self._state["splits"].values():
            kept = []
            for entry in split["shards"]:
                problem = _shard_problem(self.root / entry["name"], entry, hash_them)  # names checked on load
                if problem is None:
                    kept.append(entry)
                else:
                    (self.root / entry["name"]).unlink(missing_ok=True)
                    repaired.append(f"{entry['name']}: {problem}; its {entry['samples']} segment(s) are rebuilt")
            split["shards"] = kept
        if repaired:
            self.publish(complete=False)
        return repaired

    def _keys_in_all_manifests(self) -> set[str]:
        keys: set[str] = set()
        for name in self._manifest_names():
            for split in read_manifest(self.root, name)["splits"].values():
                for shard in split["shards"]:
                    keys.update(shard["keys"])
        return keys

    def _manifest_names(self) -> list[str]:
        names = sorted(p.name for p in self.root.glob("manifest.rank*.json"))
        if self.world_size == 1 and (self.root / MANIFEST).is_file():
            names.append(MANIFEST)
        return names

    def _listed_shards(self) -> set[str]:
        names: set[str] = set()
        for name in self._manifest_names():
            for split in read_manifest(self.root, name)["splits"].values():
                names.update(s["name"] for s in split["shards"])
        return names

    def _remove_leftovers(self) -> None:
        """Delete this rank's temporary shards and manifests, and finished-but-unlisted shards of an interrupted run."""
        listed = self._listed_shards()
        rank = "" if self.world_size == 1 else f"r{self.rank:03d}-"
        mine = re.compile(rf"^\.?{shard_pattern(self.fmt, rank)}(\.tmp)?$")
        for path in self.root.iterdir():
            if mine.match(path.name) and (path.name.endswith(".tmp") or path.name not in listed):
                path.unlink()
            elif path.name.startswith(f".{self.name}.") and path.name.endswith(".tmp"):
                path.unlink()  # a manifest write cut short; the manifest itself was never touched


def _check_own_shards(state: dict[str, Any], root: Path, where: Path, fmt: str, rank: str) -> None:
    """Refuse a manifest that lists a file this writer never writes (another name, split, rank or a link out of
    `root`): a resume deletes the listed shards it finds damaged, so it must name nothing but its own shards.
    (`parse_manifest` has refused a name listed twice.)"""
    pattern = shard_pattern(fmt, rank)
    for split, content in state["splits"].items():
        for entry in content["shards"]:
            name = entry["name"]
            inside(root, name, "shard", where)
            found = re.fullmatch(pattern, name)
            if found is None or found.group(1) != split:
                raise CacheError(
                    f"{where} lists {name!r} as a {split} shard, a name this build never writes; nothing was read, "
                    "written or deleted: restore the manifest, or build into another --out"
                )


def check_build_folder(root: Path) -> None:
    """Refuse to build into a folder of other files, or a cache whose manifests name files outside it.

    A build removes the shard-named files it does not list, and "repairs" listed ones, so its folder must be
    new, empty or a come-cache cache (a manifest, a lock or a temporary shard of one), checked before the
    build takes its lock.
    """
    if not root.is_dir():
        return
    names = sorted(p.name for p in root.iterdir())
    manifests = re.compile(rf"{re.escape(MANIFEST)}|manifest\.rank\d{{3}}\.json")
    for name in filter(manifests.fullmatch, names):
        read_manifest(root, name)  # its shard names are checked as it is parsed
    ours = re.compile(rf"{manifests.pattern}|{re.escape(BUILD_LOCK)}|\.{shard_pattern(None, ANY_RANK)}\.tmp")
    if not names or any(ours.fullmatch(n) for n in names):
        return
    shown = ", ".join(names[:3]) + (", ..." if len(names) > 3 else "")
    raise CacheError(
        f"{root} holds other files ({shown}) and no come-cache manifest; a build writes and removes shard files in "
        "its --out, so nothing was touched: choose a new or empty folder"
    )


def _shard_problem(path: Path, entry: dict[str, Any], check_sha256: bool) -> str | None:
    """What is wrong with a listed shard file (missing, other size, other sha256), or None."""
    if not path.is_file():
        return "missing"
    size = path.stat().st_size
    if size != entry["bytes"]:
        return f"{size} bytes, the manifest lists {entry['bytes']}"
    if check_sha256 and file_sha256(path) != entry["sha256"]:
        return "sha256 differs from the manifest (damaged)"
    return None


def merge_rank_manifests(root: Path | str) -> dict[str, Any]:
    """Combine the per-rank manifests of a distributed build into `manifest.json` (under the manifest lock)."""
    root = Path(root)
    with manifest_lock(root):
        paths = sorted(root.glob("manifest.rank*.json"))
        parts = [read_manifest(root, p.name) for p in paths]
        if not parts:
            raise CacheError(f"{root} holds no per-rank manifests to merge")
        for path, part in zip(paths, parts):
            rank = part.get("rank")
            if not isinstance(rank, int) or path.name != f"manifest.rank{rank:03d}.json":
                raise CacheError(f"{path} records rank {rank!r}, not the rank of its name; restore the file or rebuild")
            _check_own_shards(part, root, path, part.get("format"), f"r{rank:03d}-")
        merged = {k: v for k, v in parts[0].items() if k not in ("splits", "skipped", "complete", "rank")}
        merged["splits"] = {}
        merged["skipped"] = []
        for part in parts:
            for split, content in part["splits"].items():
                merged["splits"].setdefault(split, {"shards": []})["shards"].extend(content["shards"])
            merged["skipped"].extend(s for s in part["skipped"] if s not in merged["skipped"])
        merged["ranks"] = len(parts)
        merged["complete"] = all(p.get("complete") for p in parts) and len(parts) == parts[0].get("world_size", 0)
        write_json_atomic(root / MANIFEST, merged)
    return merged
