"""Training-free scorers on a cache's split, with the same merge-mask IoU and Spearman as training."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import torch
from torch import Tensor, nn

from come_distill.evaluation.baselines import (
    FASTVGGT_SEED,
    fastvggt_scores,
    feature_norm_scores,
    mean_similarity_scores,
    random_scores,
    tome_scores,
)
from come_distill.cache.reader import Cache, SegmentStream
from come_distill.evaluation.masks import MERGE_RATIOS, activate
from come_distill.evaluation.metrics import MergeMaskIoU, SegmentSpearman

__all__ = [
    "BASELINES", "BASELINE_LABELS", "Scorer", "evaluate_scorer", "evaluate_baselines", "predictor_scorer",
]

Scorer = Callable[[Tensor, Tensor], Tensor]
"""(features [B,S,h,w,C], teacher target [B,S,h,w]) -> activated scores [B,S,h,w], lowest merged first."""


def _random(seed: int) -> Scorer:
    gen = torch.Generator().manual_seed(seed)
    return lambda features, target: random_scores(features, generator=gen)


def _fastvggt(seed: int) -> Scorer:
    """FastVGGT reseeds its destination draw at every call, so every segment gets the same draw (its seed)."""
    return lambda features, target: fastvggt_scores(features, generator=torch.Generator().manual_seed(FASTVGGT_SEED))


BASELINES: dict[str, Callable[[int], Scorer]] = {
    "random": _random,
    "feature_norm": lambda seed: lambda features, target: feature_norm_scores(features),
    "mean_similarity": lambda seed: lambda features, target: mean_similarity_scores(features),
    "tome": lambda seed: lambda features, target: tome_scores(features),
    "fastvggt": _fastvggt,
    "inverted_teacher": lambda seed: lambda features, target: -target,  # the worst case: merges what it should keep
    "teacher": lambda seed: lambda features, target: target,  # the oracle: IoU 1, a sanity check
}
"""name -> (seed -> Scorer) for every training-free scorer; the teacher's confidence is used as it is."""

BASELINE_LABELS = {"tome": "similarity (ToMe)", "mean_similarity": "mean similarity (weak reference)"}
"""How tables and figures name a baseline where its registry name would not say what it is."""


def predictor_scorer(model: nn.Module, device: torch.device | str = "cpu") -> Scorer:
    """A trained predictor as a Scorer: its raw scores through `activate`, as the exported predictor outputs."""

    @torch.no_grad()
    def scorer(features: Tensor, target: Tensor) -> Tensor:
        return activate(model(features.to(device))).to(features.device)

    return scorer


def evaluate_scorer(
    cache: Cache, split: str, layer: int, target: str, scorer: Scorer,
    ratios: tuple[float, ...] = MERGE_RATIOS, group: tuple[int, int] = (3, 3),
) -> dict[str, float]:
    """IoU@p (mean and 95% CI), mean IoU and Spearman of `scorer` over every segment of `split`."""
    iou, spearman = MergeMaskIoU(ratios, group), SegmentSpearman()
    for item in SegmentStream(cache, split, layer, target):
        features, conf = item["features"][None].float(), item["target"][None].float()
        scores = scorer(features, conf)
        iou.update(scores, conf)
        spearman.update(scores, conf)
    out = {k: float(v) for k, v in iou.compute().items()}
    out["spearman"] = float(spearman.compute())
    return out


def evaluate_baselines(
    cache_dir: Path | str, split: str = "test", layer: int | None = None, target: str = "depth",
    ratios: tuple[float, ...] = MERGE_RATIOS, group: tuple[int, int] = (3, 3), seed: int = 0,
    names: tuple[str, ...] = tuple(BASELINES),
) -> dict[str, dict[str, float]]:
    """Every baseline of `names` on one split of a cache, keyed by baseline name."""
    cache = Cache(cache_dir)
    layer = cache.check_layer(layer)
    return {name: evaluate_scorer(cache, split, layer, target, BASELINES[name](seed), ratios, group) for name in names}

