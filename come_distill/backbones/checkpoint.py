"""Finding, reading and strictly loading teacher checkpoints.

A checkpoint source is a local ``model.safetensors`` / ``model.pt`` file, a directory holding
one of them, or a Hugging Face repository id (``facebook/VGGT-1B``, pinned to a commit, tag or branch
as ``facebook/VGGT-1B@<revision>``) fetched with ``huggingface_hub.hf_hub_download``
(``model.safetensors`` preferred, ``model.pt`` as fallback).
Loading is strict: every tensor the built model needs must be present with its shape; keys
under the prefixes of parts the model does not build (e.g. VGGT's ``camera_head.``) are
ignored; anything else means the checkpoint belongs to another architecture.
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import torch
from torch import Tensor, nn

from come_distill.common.hashing import file_sha256

__all__ = [
    "CheckpointError",
    "CheckpointInfo",
    "check_state_dict",
    "load_checkpoint",
    "read_state_dict",
    "resolve_checkpoint",
]

#: File names looked up in a directory or a Hugging Face repository, in order of preference.
CHECKPOINT_FILES = ("model.safetensors", "model.pt")
_SUFFIXES = (".safetensors", ".pt", ".pth", ".bin")
_HF_REPO_ID = re.compile(r"^[\w.-]+/[\w.-]+$")
_SHOWN_KEYS = 5


class CheckpointError(RuntimeError):
    """A checkpoint cannot be found, read, or does not fit the model."""


@dataclass(frozen=True)
class CheckpointInfo:
    """The weights file a model was loaded from (recorded in the cache manifest)."""

    path: Path
    sha256: str

    def to_dict(self) -> dict[str, str]:
        return {"path": str(self.path), "sha256": self.sha256}


def offline_hint(repo_id: str, revision: str | None = None) -> str:
    """What to run where the Hub cannot be reached: the `hf` CLI's download, then the path as a flag."""
    pin = f" --revision {revision}" if revision else ""
    return (f"download the checkpoint ({' or '.join(CHECKPOINT_FILES)}) on a machine with internet access, e.g. "
            f"`hf download {repo_id} {CHECKPOINT_FILES[0]}{pin}`, and pass the file with --checkpoint PATH "
            "(checkpoint=PATH from Python)")


def _download(repo_id: str, revision: str | None = None) -> Path:
    """A checkpoint file of a Hugging Face repository at `revision`: from the local cache if there, else downloaded."""
    from huggingface_hub import hf_hub_download
    from huggingface_hub.errors import (
        EntryNotFoundError,
        LocalEntryNotFoundError,
        RepositoryNotFoundError,
        RevisionNotFoundError,
    )

    for filename in CHECKPOINT_FILES:
        try:
            return Path(hf_hub_download(repo_id, filename, revision=revision, local_files_only=True))
        except LocalEntryNotFoundError:
            continue
    for filename in CHECKPOINT_FILES:
        try:
            return Path(hf_hub_download(repo_id, filename, revision=revision))
        except LocalEntryNotFoundError as error:  # offline, or the Hub is unreachable
            raise CheckpointError(
                f"cannot download checkpoint {repo_id!r}: the Hugging Face Hub is unreachable or offline "
                f"(HF_HUB_OFFLINE) and the file is not in the local cache; {offline_hint(repo_id, revision)}"
            ) from error
        except EntryNotFoundError:  # the repository has no such file: try the next name
            continue
        except RevisionNotFoundError as error:
            raise CheckpointError(f"Hugging Face repository {repo_id!r} has no revision {revision!r}") from error
        except RepositoryNotFoundError as error:
            raise CheckpointError(f"Hugging Face repository {repo_id!r} not found (or it needs a login)") from error
    raise CheckpointError(f"Hugging Face repository {repo_id!r} has none of {', '.join(CHECKPOINT_FILES)}")


def resolve_checkpoint(source: str | os.PathLike[str]) -> Path:
    """Local path of the checkpoint file for a file, a directory, or a Hugging Face repo id (``id@revision``)."""
    path = Path(source).expanduser()
    if path.is_file():
        return path
    if path.is_dir():
        for filename in CHECKPOINT_FILES:
            if (path / filename).is_file():
                return path / filename
        raise CheckpointError(f"directory {path} holds none of {', '.join(CHECKPOINT_FILES)}")
    text = str(source)
    repo_id, pinned, revision = text.partition("@")
    if _HF_REPO_ID.match(repo_id) and not repo_id.endswith(_SUFFIXES) and (revision or not pinned):
        return _download(repo_id, revision or None)
    raise FileNotFoundError(
        f"checkpoint {text!r} does not exist (expected a file, a directory or a Hugging Face repo id)"
    )


def read_state_dict(path: str | os.PathLike[str]) -> dict[str, Tensor]:
    """Tensors of a ``.safetensors`` file or a ``torch.save``-d state dict, on the CPU."""
    from safetensors.torch import load_file

    path = Path(path)
    try:
        if path.suffix == ".safetensors":
            return load_file(path, device="cpu")
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:
        raise CheckpointError(
            f"cannot read checkpoint {path} ({type(error).__name__}: {error}): it is not a safetensors file nor a "
            "torch.save-d state dict, or it is truncated; point --checkpoint at the released model.safetensors / "
            "model.pt (or its folder), downloaded again if it was cut short"
        ) from error
    if not isinstance(state, dict) or not all(isinstance(value, Tensor) for value in state.values()):
        raise CheckpointError(f"{path} does not hold a flat state dict of tensors")
    return state


def _listing(keys: Sequence[str]) -> str:
    shown = ", ".join(keys[:_SHOWN_KEYS])
    return f"{len(keys)} ({shown}{', ...' if len(keys) > _SHOWN_KEYS else ''})"


def check_state_dict(
    model: nn.Module, state: dict[str, Tensor], ignore_prefixes: Sequence[str] = (), source: str = "checkpoint"
) -> dict[str, Tensor]:
    """The entries of ``state`` that ``model`` needs; raises :class:`CheckpointError` on any mismatch."""
    expected = model.state_dict()
    ignored = tuple(ignore_prefixes)
    missing = [key for key in expected if key not in state]
    unexpected = [key for key in state if key not in expected and not key.startswith(ignored)]
    mismatched = [
        f"{key} {list(state[key].shape)} vs {list(value.shape)}"
        for key, value in expected.items()
        if key in state and state[key].shape != value.shape
    ]
    problems = []
    if missing:
        problems.append(f"missing keys: {_listing(missing)}")
    if unexpected:
        problems.append(f"unexpected keys: {_listing(unexpected)}")
    if mismatched:
        problems.append(f"shape mismatches (checkpoint vs model): {_listing(mismatched)}")
    if problems:
        hint = (
            "it looks like another architecture: check the configuration (encoder size, embed_dim, depth, heads)"
            if unexpected or mismatched
            else "it is incomplete or belongs to another architecture"
        )
        raise CheckpointError(f"{source} does not fit the model ({hint}); " + "; ".join(problems))
    return {key: state[key] for key in expected}


def load_checkpoint(
    model: nn.Module,
    source: str | os.PathLike[str],
    ignore_prefixes: Sequence[str] = (),
    *,
    assign: bool = False,
    strip_prefix: str = "",
    rename: Callable[[dict[str, Tensor]], dict[str, Tensor]] | None = None,
) -> CheckpointInfo:
    """Strictly load ``source`` (file, directory or Hugging Face repo id) into ``model``.

    ``assign=True`` makes the model take the checkpoint's tensors instead of copying into its
    own, so a model built on the ``meta`` device (no memory, no initialisation) can be loaded.
    ``strip_prefix`` is removed from the keys that start with it (Depth Anything 3's api class saves its
    network as ``model.``), so files with and without it load alike. ``rename`` then maps the read state
    dict to the model's names (MapAnything: the aliases a ``save_pretrained`` file keeps).
    """
    path = resolve_checkpoint(source)
    state = read_state_dict(path)
    if strip_prefix:
        state = {key.removeprefix(strip_prefix): value for key, value in state.items()}
    if rename is not None:
        state = rename(state)
    state = check_state_dict(model, state, ignore_prefixes, source=f"checkpoint {path}")
    model.load_state_dict(state, assign=assign)
    return CheckpointInfo(path=path.resolve(), sha256=file_sha256(path))


M = TypeVar("M", bound=nn.Module)


def build_network(
    factory: Callable[[], M], checkpoint: str | os.PathLike[str] | None, seed: int,
    ignore_prefixes: Callable[[M], Sequence[str]] = lambda model: (),
    strip_prefix: str = "",
    rename: Callable[[dict[str, Tensor]], dict[str, Tensor]] | None = None,
) -> tuple[M, CheckpointInfo | None]:
    """The network `factory` makes: seeded weights without a checkpoint; with one, built on the meta device
    and given the checkpoint's tensors (as float32), so a 1B-parameter model is never initialised for nothing.

    The checkpoint is located (and downloaded) before the network is built, so a missing file fails fast.
    """
    if checkpoint is None:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            return factory(), None
    path = resolve_checkpoint(checkpoint)
    with torch.device("meta"):
        model = factory()
    info = load_checkpoint(model, path, ignore_prefixes(model), assign=True, strip_prefix=strip_prefix, rename=rename)
    return model.float(), info
