"""What a run should have logged, recomputed outside Lightning from the cache and a predictor."""

from __future__ import annotations

import torch

from come_distill.cache.reader import Cache
from come_distill.cache.stream import SegmentStream
from come_distill.evaluation.masks import activate
from come_distill.evaluation.metrics import MergeMaskIoU


@torch.no_grad()
def split_iou(predictor: torch.nn.Module, cache_dir, split: str, layer: int, target: str,
              group: tuple[int, int] = (3, 3)) -> dict[str, float]:
    """MergeMaskIoU of `predictor`'s activated scores against the cached teacher confidence, one segment at a time."""
    metric = MergeMaskIoU(group=group)
    predictor = predictor.eval()
    for item in SegmentStream(Cache(cache_dir), split, layer, target):
        metric.update(activate(predictor(item["features"][None].float()).float()), item["target"][None].float())
    return {k: float(v) for k, v in metric.compute().items()}
