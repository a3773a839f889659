"""Any geometric transformer as a teacher, through forward hooks on its encoder blocks.

For models implemented in their own packages (Pi3, MapAnything, Depth Anything 3, ...):
give the module, the dotted path of its encoder block list, how many prefix tokens (class
and registers) precede the patch tokens, how to run it, and how to read its confidence::

    teacher = GenericTeacher(
        pi3, "encoder.blocks", patch_size=14, num_prefix_tokens=5,
        run=lambda model, images: model(images),
        confidence=lambda out: {"depth": out["conf"].squeeze(-1)},
        targets=["depth"], name="pi3",
    )
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from torch import Tensor, nn

from come_distill.backbones.checkpoint import CheckpointInfo
from come_distill.backbones.teacher import Teacher
from come_distill.common.hashing import file_sha256

__all__ = ["GenericTeacher"]

ConfidenceExtractor = Callable[[Any], Mapping[str, Tensor]]


def _read_keys(keys: dict[str, str]) -> ConfidenceExtractor:
    """Extractor returning ``{target: output[key]}`` (or ``output.key`` for non-mapping outputs)."""

    def extract(output: Any) -> dict[str, Tensor]:
        if isinstance(output, Mapping):
            return {target: output[key] for target, key in keys.items()}
        return {target: getattr(output, key) for target, key in keys.items()}

    return extract


class GenericTeacher(Teacher):
    """A teacher around any ``nn.Module`` whose encoder blocks output ``[B*S, prefix + h*w, C]`` tokens.

    Args:
        model: The network (weights already loaded); it is frozen.
        blocks: Dotted path of the encoder block list in ``model`` (e.g. ``"aggregator.patch_embed.blocks"``).
        patch_size: Patch size in pixels.
        num_prefix_tokens: Tokens before the patch tokens in a block's output (class + registers).
        run: ``run(model, images) -> output`` with images ``[B, S, 3, H, W]`` in [0, 1].
        confidence: ``(output) -> {target: [B, S, H, W]}``, or ``{target: key}`` to read
            ``output[key]`` (mapping outputs) or ``output.key`` (objects).
        targets: Targets the callable ``confidence`` returns (implied by a mapping).
        name: Teacher name for messages and the manifest.
        feature_dim: Token channels; by default the width of the first block's first LayerNorm.
        default_image_size: ``(H, W)`` the model is meant to run at.
        config: JSON-able configuration recorded by :meth:`describe`.
        checkpoint: The weights file ``model`` was loaded from, recorded (path and sha256).
    """

    def __init__(
        self,
        model: nn.Module,
        blocks: str,
        *,
        patch_size: int,
        num_prefix_tokens: int,
        run: Callable[[nn.Module, Tensor], Any],
        confidence: ConfidenceExtractor | Mapping[str, str],
        targets: Sequence[str] | None = None,
        name: str = "generic",
        feature_dim: int | None = None,
        default_image_size: tuple[int, int] = (518, 518),
        config: Mapping[str, Any] | None = None,
        checkpoint: str | os.PathLike[str] | None = None,
    ) -> None:
        block_list = model.get_submodule(blocks)
        if not isinstance(block_list, (nn.ModuleList, nn.Sequential)):
            raise TypeError(f"{blocks!r} is a {type(block_list).__name__}, not a ModuleList/Sequential of blocks")
        if isinstance(confidence, Mapping):
            targets = tuple(confidence)
            confidence = _read_keys(dict(confidence))
        elif targets is None:
            raise ValueError("a callable confidence extractor needs the targets it returns (targets=[...])")
        if feature_dim is None:
            norms = [m for m in block_list[0].modules() if isinstance(m, nn.LayerNorm)]
            if not norms:
                raise ValueError("cannot infer feature_dim from the blocks (no LayerNorm); pass feature_dim")
            feature_dim = norms[0].normalized_shape[-1]
        info = CheckpointInfo(os.path.abspath(checkpoint), file_sha256(checkpoint)) if checkpoint is not None else None
        described = {"blocks": blocks, "num_prefix_tokens": num_prefix_tokens, **(config or {})}
        super().__init__(
            model,
            name=name,
            patch_size=patch_size,
            num_layers=len(block_list),
            feature_dim=feature_dim,
            base_targets=targets,
            default_image_size=default_image_size,
            config=described,
            checkpoint=info,
        )
        self.blocks = blocks
        self.num_prefix_tokens = num_prefix_tokens
        self.run = run
        self.extract_confidence = confidence

    def compute(
        self, images: Tensor, layers: tuple[int, ...], targets: tuple[str, ...]
    ) -> tuple[dict[int, Tensor], dict[str, Tensor]]:
        batch, frames, _, height, width = images.shape
        grid = (height // self.patch_size, width // self.patch_size)
        captured: dict[int, Tensor] = {}
        block_list = self.model.get_submodule(self.blocks)

        def capture(layer: int) -> Callable[..., None]:
            def hook(module: nn.Module, args: Any, output: Any) -> None:
                captured[layer] = output[0] if isinstance(output, tuple) else output

            return hook

        handles = [block_list[layer - 1].register_forward_hook(capture(layer)) for layer in layers]
        try:
            output = self.run(self.model, images)
        finally:
            for handle in handles:
                handle.remove()

        features = {}
        for layer in layers:
            if layer not in captured:
                raise RuntimeError(f"block {layer} of {self.name} did not run during run(model, images)")
            tokens = captured[layer]
            rows, columns = batch * frames, self.num_prefix_tokens + grid[0] * grid[1]
            if tuple(tokens.shape[:2]) != (rows, columns):
                raise ValueError(
                    f"block {layer} of {self.name} output {list(tokens.shape)}; expected [{rows}, {columns}, C] "
                    f"(B*S frames, {self.num_prefix_tokens} prefix + {grid[0]}x{grid[1]} patch tokens)"
                )
            features[layer] = tokens[:, self.num_prefix_tokens :].reshape(batch, frames, *grid, -1)

        confidence = dict(self.extract_confidence(output)) if targets else {}
        for target in targets:
            if target not in confidence:
                raise ValueError(f"the confidence extractor of {self.name} returned no {target!r}")
            if tuple(confidence[target].shape) != (batch, frames, height, width):
                raise ValueError(
                    f"confidence {target!r} of {self.name} has shape {list(confidence[target].shape)}; "
                    f"expected [{batch}, {frames}, {height}, {width}]"
                )
        return features, confidence
