"""Which device a command runs on: `auto` is this process's GPU when there is one (LOCAL_RANK under torchrun)."""

from __future__ import annotations

import os

import torch

from come_distill.common.errors import UsageError

__all__ = ["resolve_device"]


def resolve_device(device: str) -> torch.device:
    """`auto` = this process's GPU (LOCAL_RANK under torchrun) when there is one, else the CPU."""
    if device == "auto":
        device = f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}" if torch.cuda.is_available() else "cpu"
    try:
        resolved = torch.device(device)
    except RuntimeError as err:
        raise UsageError(f"--device {device!r} is not a device ({err}); use auto, cpu, cuda or cuda:N") from None
    if resolved.type == "cuda":
        if not torch.cuda.is_available():
            raise UsageError(f"--device {device}: this torch build or machine has no CUDA GPU; use --device cpu")
        if (resolved.index or 0) >= torch.cuda.device_count():
            raise UsageError(f"--device {device}: this machine has {torch.cuda.device_count()} CUDA GPU(s)")
    return resolved
