"""Named teacher presets (timm-style): ``@register_teacher("name")`` and ``build("name", ...)``."""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any, TypeVar

from .teacher import Teacher

__all__ = ["available", "build", "register_teacher"]

TeacherFactory = Callable[..., Teacher]
F = TypeVar("F", bound=TeacherFactory)

_PRESETS: dict[str, TeacherFactory] = {}


def register_teacher(name: str) -> Callable[[F], F]:
    """Register ``factory(checkpoint=None, **kwargs) -> Teacher`` under ``name``."""

    def decorator(factory: F) -> F:
        if name in _PRESETS:
            raise ValueError(f"teacher preset {name!r} is already registered")
        _PRESETS[name] = factory
        return factory

    return decorator


def available() -> list[str]:
    """Names of the registered teacher presets."""
    return sorted(_PRESETS)


def build(name: str, checkpoint: str | os.PathLike[str] | None = None, **kwargs: Any) -> Teacher:
    """Build the teacher preset ``name``.

    Args:
        name: A name from :func:`available`.
        checkpoint: Weights: a local file or directory, or a Hugging Face repo id; ``None``
            uses the preset's default (see the preset's docstring).
        **kwargs: Preset options (e.g. ``targets=["depth"]`` to build only the heads those
            targets need, ``seed``) and configuration overrides (e.g. ``img_size``).
    """
    try:
        factory = _PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown teacher {name!r}; available: {', '.join(available())}") from None
    return factory(checkpoint=checkpoint, **kwargs)
