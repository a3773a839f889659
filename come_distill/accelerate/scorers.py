"""Scorers for the merging runtime: a trained predictor, and the baselines of ``come_distill.evaluation.scorers``.

A scorer maps the patch features at layer L ``[B, S, h, w, C]`` to *activated* scores ``[B, S, h, w]``
(higher = more confident = kept), what ``run_merged`` takes. The evaluation's scorers also take the
teacher's patch-pooled confidence (the oracle ``teacher`` and ``inverted_teacher`` read it); here it is
the dense run's confidence of the segment, bound to the scorer per segment.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import torch
from torch import Tensor

from come_distill.evaluation.scorers import BASELINES, predictor_scorer
from come_distill.predictor import ConfidencePredictor

__all__ = ["PREDICTOR", "Scorer", "SegmentScorer", "TINY_PREDICTOR", "available", "make_scorer"]

PREDICTOR = "predictor"
"""Name of the trained predictor among the scorers."""

TINY_PREDICTOR = Path(__file__).resolve().parents[1] / "checkpoints" / "predictor-vggt-tiny-synthetic-l4.safetensors"
"""The shipped predictor of ``vggt-tiny-synthetic`` at layer 4 (``data_prep/train_tiny_predictor.py``)."""

Scorer = Callable[[Tensor], Tensor]
"""features [B, S, h, w, C] -> activated scores [B, S, h, w]."""

SegmentScorer = Callable[[Tensor], Scorer]
"""The dense run's pooled confidence [B, S, h, w] of a segment -> that segment's scorer."""


def available() -> list[str]:
    """Scorer names: the predictor, then the baselines."""
    return [PREDICTOR, *BASELINES]


def make_scorer(
    name: str, seed: int = 0, predictor: ConfidencePredictor | None = None, device: torch.device | str = "cpu"
) -> SegmentScorer:
    """The named scorer, to be bound to each segment's dense confidence."""
    if name == PREDICTOR:
        if predictor is None:
            raise ValueError("the 'predictor' scorer needs a trained predictor (--predictor PATH)")
        scorer = predictor_scorer(predictor.to(device).eval(), device)
    elif name in BASELINES:
        scorer = BASELINES[name](seed)
    else:
        raise ValueError(f"unknown scorer {name!r}; available: {', '.join(available())}")
    return lambda confidence: lambda features: scorer(features, confidence.to(features.device)).to(features.device)
