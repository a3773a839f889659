"""Training-free scorers for [B, S, h, w, C] patch features -> [B, S, h, w] scores (higher = more confident).

They are the floor a distilled predictor has to beat on merge-mask IoU.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def random_scores(features: Tensor, generator: torch.Generator | None = None) -> Tensor:
    """Uniform random scores: the chance level of every metric."""
    device = generator.device if generator is not None else features.device
    return torch.rand(features.shape[:-1], generator=generator, device=device).to(features.device)


def feature_norm_scores(features: Tensor) -> Tensor:
    """L2 norm of each patch feature, positive sign: larger activations = more confident.

    Textured, structured patches tend to have larger feature norms than flat or empty ones (sky,
    blank walls), which are the regions geometric transformers are least confident about. Use
    ``-feature_norm_scores`` for the opposite hypothesis.
    """
    return torch.linalg.vector_norm(features.float(), dim=-1)


def similarity_scores(features: Tensor) -> Tensor:
    """Minus the mean cosine similarity of each patch to the other patches of its frame (ToMe-style redundancy).

    A patch much like the rest of its frame is redundant, so it scores low and is merged first.
    The sum over the others is Σ_j f_j − f_i on unit vectors, so it costs O(N·C) per frame, not O(N²·C).
    """
    *lead, h, w, c = features.shape
    unit = F.normalize(features.float().reshape(*lead, h * w, c), dim=-1)
    others = unit.sum(dim=-2, keepdim=True) - unit
    mean_similarity = (unit * others).sum(dim=-1) / max(h * w - 1, 1)
    return -mean_similarity.reshape(*lead, h, w)
