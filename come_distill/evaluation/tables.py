"""Markdown tables: the one writer every report calls (each chooses its own columns), and the scorer table."""

from __future__ import annotations

from collections.abc import Iterable, Sequence

from come_distill.evaluation.evaluate import BASELINE_LABELS
from come_distill.evaluation.masks import MERGE_RATIOS

__all__ = ["format_table", "markdown_table"]


def markdown_table(head: Sequence[str], rows: Iterable[Sequence[str]]) -> list[str]:
    """The lines of a Markdown table: the header, its rule and one line per row of cells, already formatted."""
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(cells) + " |" for cells in rows]
    return lines


def format_table(rows: dict[str, dict[str, float]], ratios: tuple[float, ...] = MERGE_RATIOS) -> str:
    """A Markdown table: one row per scorer (baselines by their label), IoU at each ratio, mean IoU and Spearman."""
    head = ["scorer", *(f"IoU@{p:g}" for p in ratios), "mean IoU", "Spearman"]
    return "\n".join(markdown_table(head, (
        [BASELINE_LABELS.get(name, name), *(f"{m[f'iou@{p:g}']:.3f}" for p in ratios),
         f"{m['iou_mean']:.3f}", f"{m['spearman']:.3f}"]
        for name, m in rows.items()
    )))
