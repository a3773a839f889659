"""The Co-Me merging runtime (stage 2): merge tokens after layer L, attend with the weight bias, split back.

Usage::

    from come_distill.merging import MergeSettings, run_merged, run_dense
    out = run_merged(teacher, images, scorer, MergeSettings(ratio=0.5, group=(3, 3)), layer=15)
    dense = run_dense(teacher, images, layer=15)

The building blocks (:func:`merge_tokens`, :func:`split_tokens`, :func:`merged_attention`,
:func:`run_block`) work on any tokens; ``docs/merging.md`` describes the layout and the switches.
"""

from come_distill.merging import teachers  # noqa: F401  (registers the VGGT and Pi3 runtimes)
from come_distill.merging.attention import BACKENDS, merged_attention
from come_distill.merging.blocks import run_block
from come_distill.merging.runtime import (
    MergedOutput,
    Merger,
    MergeSettings,
    Scorer,
    TeacherRuntime,
    register_runtime,
    run_dense,
    run_merged,
    runtime_for,
)
from come_distill.merging.segments import Segments
from come_distill.merging.tokens import MODES, MergedTokens, MergeLayout, merge_layout, merge_tokens, split_tokens

__all__ = [
    "BACKENDS",
    "MODES",
    "MergeLayout",
    "MergeSettings",
    "MergedOutput",
    "MergedTokens",
    "Merger",
    "Scorer",
    "Segments",
    "TeacherRuntime",
    "merge_layout",
    "merge_tokens",
    "merged_attention",
    "register_runtime",
    "run_block",
    "run_dense",
    "run_merged",
    "runtime_for",
    "split_tokens",
]
