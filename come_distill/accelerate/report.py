"""Aggregates of the per-segment measurements and the text outputs: results.csv and summary.md.

A row is one (scorer, p, group): every per-segment figure (:data:`SEGMENT_KEYS`) as mean and half-width of the 95%
interval over segments, the share of patches merged, the token, time and FLOP ratios, and where the run has the
depth bounds, the scorer's position between them (:data:`BOUND_POSITION`). summary.md leads with accuracy against
the ground truth and fidelity to the dense model at each p (equal token counts), then where the depth changed by
group kind, then every error by pixel set, then what each scorer costs.
Files are written to a temporary name and renamed, so a file that exists is complete.
"""

from __future__ import annotations

import csv
import math
import statistics
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from come_distill.accelerate.depth import GROUP_KINDS, METRICS, PIXEL_SETS
from come_distill.common.files import write_atomic
from come_distill.evaluation.scorers import scorer_entry
from come_distill.evaluation.statistics import half_width
from come_distill.evaluation.tables import markdown_table, mean_pm

__all__ = [
    "ACCURACY_COLUMNS",
    "BEST_BOUND",
    "BOUND_POSITION",
    "COST_KEYS",
    "ERROR_KEYS",
    "FIDELITY_COLUMNS",
    "FIDELITY_KEY",
    "HEADLINE_KEYS",
    "KIND_KEYS",
    "REFERENCES",
    "SEGMENT_KEYS",
    "SETTING_KEYS",
    "WORST_BOUND",
    "aggregate",
    "bound_positions",
    "by_kind_table",
    "mean_ci",
    "position_between",
    "read_results_csv",
    "scorer_title",
    "write_results_csv",
    "write_summary",
]

REFERENCES = {
    "vs_dense": "merged model vs the dense model",
    "vs_gt": "merged model vs ground truth",
    "dense_vs_gt": "dense model vs ground truth (same pixel sets)",
}
"""What each error is measured between."""

ERROR_KEYS = tuple(f"{ref}_{m}_{s}" for ref in REFERENCES for m in METRICS for s in PIXEL_SETS)
"""Per-segment error names: reference, metric (L1 and AbsRel after scale alignment, delta < 1.25), pixel set."""

GT_CHANGE_KEYS = ("gt_change_delta_all", "gt_change_absrel_all")
"""Per segment, the merged model's delta < 1.25 and AbsRel against the truth minus the dense model's, same pixels."""

_MEASURED_KINDS = tuple(kind for kind in GROUP_KINDS if kind != "invalid")  # a pure invalid group has no valid pixel
KIND_KEYS = (*(f"groups_{k}" for k in GROUP_KINDS), *(f"merged_{k}" for k in GROUP_KINDS),
             *(f"vs_dense_absrel_in_{k}" for k in _MEASURED_KINDS), *(f"change_in_{k}" for k in _MEASURED_KINDS),
             "change_unmerged")
"""Per segment by group kind (``depth.segment_errors``): the share of groups of each kind, of merged groups, the
AbsRel against the dense depth in the merged groups of each kind and their share of the depth change."""

SEGMENT_KEYS = (*ERROR_KEYS, *GT_CHANGE_KEYS, *KIND_KEYS)
"""Every per-segment figure a row averages (with its 95% half-width, ``KEY_ci``)."""

FIDELITY_KEY = "vs_dense_absrel_all"
"""Fidelity to the dense model: AbsRel of the merged depth against the dense depth, all valid pixels."""

BEST_BOUND, WORST_BOUND = "smoothness_oracle", "inverted_smoothness_oracle"
"""The bounds a scorer is placed between: merging the groups whose dense depth is smoothest first, roughest first."""

BOUND_POSITION = "bound_position"
"""(fidelity - the best bound's) / (the worst bound's - the best bound's) at the same p and group: 0 at the best
bound, 1 at the worst; from the rows' means; NaN without both bounds."""

COST_KEYS = ("speedup", "dense_ms", "merged_ms", "flop_ratio", "flop_ratio_theory", "scorer_gflops", "scorer_ms")
"""Per-row cost figures (measured on the timing segments, not averaged over all; FLOPs on the first segment): the
scorer's own GFLOPs and milliseconds per segment beside the merged and dense teacher's."""

SETTING_KEYS = ("variant", "positions")
"""The merged runtime's settings a row ran with (``MergeSettings``), copied from its measurements."""

HEADLINE_KEYS = ("vs_gt_delta_all", "dense_vs_gt_delta_all", "gt_change_delta_all", "vs_gt_absrel_all",
                 "dense_vs_gt_absrel_all", "gt_change_absrel_all", FIDELITY_KEY)
"""results.csv's first error columns, as summary.md's first table."""

_HEAD = ("scorer", "p", "group", *SETTING_KEYS, "segments", "merged_share", "token_ratio")


def mean_ci(values: Iterable[float]) -> tuple[float, float]:
    """Mean and 95% half-width of the finite values; NaN where there are none (half-width: fewer than two).

    The interval is the project's one (`evaluation.statistics.half_width`: Student t over the values), not clipped (a
    depth error has no upper bound).
    """
    finite = [v for v in values if math.isfinite(v)]
    if not finite:
        return math.nan, math.nan
    if len(finite) == 1:
        return finite[0], math.nan
    return statistics.fmean(finite), half_width(statistics.stdev(finite), len(finite))


def aggregate(
    measurements: Sequence[Mapping[str, Any]], costs: Mapping[tuple[str, float, str], Mapping[str, float]]
) -> list[dict[str, Any]]:
    """Rows per (scorer, p, group) in first-seen order from per-segment measurements and the cost figures.

    A measurement has ``scorer``, ``p``, ``group`` ('3x3'), ``merged_share``, ``token_ratio`` and the
    :data:`SEGMENT_KEYS` it could compute; ``costs[(scorer, p, group)]`` holds :data:`COST_KEYS`. Each row also
    gets its :data:`BOUND_POSITION` (:func:`bound_positions`).
    """
    groups: dict[tuple[str, float, str], list[Mapping[str, Any]]] = {}
    for m in measurements:
        groups.setdefault((m["scorer"], m["p"], m["group"]), []).append(m)
    rows = []
    for (scorer, p, group), ms in groups.items():
        row: dict[str, Any] = {"scorer": scorer, "p": p, "group": group}
        row.update({k: ms[0][k] for k in SETTING_KEYS if k in ms[0]})
        row["segments"] = len(ms)
        row["merged_share"] = statistics.fmean(m["merged_share"] for m in ms)
        row["token_ratio"] = statistics.fmean(m["token_ratio"] for m in ms)
        cost = costs.get((scorer, p, group), {})
        row.update({k: cost.get(k, math.nan) for k in COST_KEYS})
        for key in SEGMENT_KEYS:
            row[key], row[f"{key}_ci"] = mean_ci(m.get(key, math.nan) for m in ms)
        rows.append(row)
    for row, position in zip(rows, bound_positions(rows)):
        row[BOUND_POSITION] = position
    return rows


def bound_positions(rows: Sequence[Mapping[str, Any]], key: str = FIDELITY_KEY) -> list[float]:
    """Each row's ``key`` placed between the bounds' at its p and group: (value - best) / (worst - best), 0 at
    :data:`BEST_BOUND`, 1 at :data:`WORST_BOUND`; NaN where either bound is missing or they are equal."""
    means = {(r["scorer"], r["p"], r["group"]): r[key] for r in rows}
    return [position_between(row[key], means.get((BEST_BOUND, row["p"], row["group"]), math.nan),
                             means.get((WORST_BOUND, row["p"], row["group"]), math.nan)) for row in rows]


def position_between(value: float, best: float, worst: float) -> float:
    """(value - best) / (worst - best): 0 at the best bound, 1 at the worst; NaN where the bounds are missing or
    equal."""
    span = worst - best
    return (value - best) / span if math.isfinite(span) and span != 0 else math.nan


def _columns() -> list[str]:
    errors = [*HEADLINE_KEYS, *(k for k in SEGMENT_KEYS if k not in HEADLINE_KEYS)]
    head = [*_HEAD, *(k for key in HEADLINE_KEYS for k in (key, f"{key}_ci")), BOUND_POSITION, *COST_KEYS]
    return [*head, *(k for key in errors[len(HEADLINE_KEYS):] for k in (key, f"{key}_ci"))]


def _cell(value: Any) -> str:
    return f"{value:.6g}" if isinstance(value, float) else str(value)


def write_results_csv(path: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    """results.csv: one row per (scorer, p, group), every figure; NaN where a figure does not apply."""
    lines = [",".join(_columns())]
    lines += [",".join(_cell(row.get(c, math.nan)) for c in _columns()) for row in rows]
    write_atomic(path, "\n".join(lines) + "\n")


def read_results_csv(path: Path) -> list[dict[str, Any]]:
    """results.csv back as rows: numbers as float (``segments`` int), ``scorer``, ``group`` and the settings as
    text."""
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    text = {"scorer", "group", *SETTING_KEYS}
    return [{k: v if k in text else int(v) if k == "segments" else float(v) for k, v in r.items()} for r in rows]


def scorer_title(name: str) -> str:
    """How tables and figures name a scorer: its name, and "(oracle)" where it reads the dense run's outputs and
    its name does not say so already."""
    try:
        reads_dense = scorer_entry(name).reads_dense
    except ValueError:
        return name
    return f"{name} (oracle)" if reads_dense and "oracle" not in name else name


def _signed(row: Mapping[str, Any], key: str) -> str:
    """A change: signed mean ± half-width (– without a mean)."""
    mean, half = row[key], row[f"{key}_ci"]
    if not math.isfinite(mean):
        return "–"
    return f"{mean:+.4f}" if not math.isfinite(half) else f"{mean:+.4f} ± {half:.4f}"


def _times(value: float) -> str:
    return f"{value:.2f}x" if math.isfinite(value) else "–"


def _figure(value: float, spec: str) -> str:
    return format(value, spec) if math.isfinite(value) else "–"


def _finite(rows: Iterable[Mapping[str, Any]], key: str) -> bool:
    return any(math.isfinite(r[key]) for r in rows)


ACCURACY_COLUMNS = (
    ("δ<1.25 vs truth", lambda r: mean_pm(r, "vs_gt_delta_all")),
    ("dense, same pixels", lambda r: mean_pm(r, "dense_vs_gt_delta_all")),
    ("change", lambda r: _signed(r, "gt_change_delta_all")),
    ("AbsRel vs truth", lambda r: mean_pm(r, "vs_gt_absrel_all")),
    ("dense, same pixels", lambda r: mean_pm(r, "dense_vs_gt_absrel_all")),
    ("change", lambda r: _signed(r, "gt_change_absrel_all")),
)
"""summary.md's columns of accuracy against the truth beside the dense model's: (name, cell of a row)."""
FIDELITY_COLUMNS = (
    ("AbsRel vs dense", lambda r: mean_pm(r, FIDELITY_KEY)),
    ("between bounds", lambda r: _figure(r[BOUND_POSITION], ".2f")),
)
"""summary.md's columns of fidelity to the dense model and the position between the bounds."""
_COSTS = (
    ("speedup", lambda r: _times(r["speedup"])),
    ("FLOP speedup (theory)", lambda r: f"{_times(1 / r['flop_ratio'])} ({_times(1 / r['flop_ratio_theory'])})"),
)


def _headline(rows: Sequence[Mapping[str, Any]], group: str) -> list[str]:
    """Per p, a table of every scorer: accuracy against the truth beside the dense model's, fidelity to the dense
    model and the position between the bounds, at the token count that p gives."""
    columns = [("scorer", lambda r: scorer_title(r["scorer"])), ("tokens", lambda r: f"{r['token_ratio']:.3f}"),
               *(ACCURACY_COLUMNS if _finite(rows, "vs_gt_delta_all") else ()), *FIDELITY_COLUMNS, *_COSTS]
    lines = ["", f"## group {group}: accuracy against the ground truth and fidelity to the dense model", "",
             "All valid pixels; `tokens`: packed tokens after the merge layer / dense; `change`: merged minus dense "
             "model on the same pixels, per segment (its interval is over those differences). `between bounds`: "
             "AbsRel vs dense placed between the depth-smoothness oracle (0, the best bound) and its inverse "
             "(1, the worst). Speedup and FLOP speedup: dense / merged."]
    for p in dict.fromkeys(r["p"] for r in rows):
        at_p = [r for r in rows if r["p"] == p]
        share = statistics.fmean(r["merged_share"] for r in at_p)
        lines += ["", f"### p = {p:g} ({share:.0%} of the patches merged)", ""]
        lines += markdown_table([name for name, _ in columns], ([cell(r) for _, cell in columns] for r in at_p))
    return lines


def by_kind_table(rows: Sequence[Mapping[str, Any]], group: str) -> list[str]:
    """What each scorer merges by group kind at each p, the AbsRel in the merged groups of each kind and their
    share of the depth change."""
    first = rows[0]
    shares = ", ".join(f"{_figure(first[f'groups_{k}'], '.1%')} {label}" for k, label in GROUP_KINDS.items())
    measured = {k: GROUP_KINDS[k] for k in _MEASURED_KINDS}
    head = ["scorer", "p", *(f"merged: {label}" for label in GROUP_KINDS.values()),
            *(f"AbsRel vs dense in merged {label}" for label in measured.values()),
            *(f"change in merged {label}" for label in measured.values()), "change in unmerged"]
    body = ([scorer_title(r["scorer"]), f"{r['p']:g}", *(_figure(r[f"merged_{k}"], ".3f") for k in GROUP_KINDS),
             *(mean_pm(r, f"vs_dense_absrel_in_{k}") for k in measured),
             *(_figure(r[f"change_in_{k}"], ".3f") for k in measured),
             _figure(r["change_unmerged"], ".3f")] for r in rows)
    return ["", f"## group {group}: where merging changes the depth, by group kind", "",
            f"Groups of each kind (by the pixels valid against the dense model): {shares}. `merged: ...`: share of "
            "the merged groups of each kind; `AbsRel vs dense in merged ...`: on the valid pixels of the merged "
            "groups of that kind; `change in ...`: share of the depth change (the sum of |merged - dense| / dense "
            "over all valid pixels) on those pixels.", "", *markdown_table(head, body)]


def _details(rows: Sequence[Mapping[str, Any]], ref: str) -> list[str]:
    names = {"l1": "L1", "absrel": "AbsRel", "delta": "δ<1.25"}
    head = ["scorer", "p", "merged", *(f"{names[m]} {s}" for m in METRICS for s in ("unmerged", "all"))]
    return markdown_table(head, (
        [scorer_title(row["scorer"]), f"{row['p']:g}", f"{row['merged_share']:.2f}",
         *(mean_pm(row, f"{ref}_{m}_{s}") for m in METRICS for s in ("unmerged", "all"))]
        for row in rows
    ))


def write_summary(path: Path, rows: Sequence[Mapping[str, Any]], meta: Mapping[str, Any]) -> None:
    """summary.md: what ran; per group the accuracy and fidelity at each p, then the group-kind split; then per group
    and reference every error by pixel set; then what each scorer costs."""
    lines = [f"# come-accelerate: {meta['model']} with merging after layer {meta['layer']}", ""]
    lines += [f"- {k}: {v}" for k, v in meta.items()]
    lines += ["", "Errors: mean ± half-width of the 95% interval over segments (Student t: t x std / sqrt(n)). The "
              "prediction is scaled by mean(reference) / mean(prediction) over the valid unmerged pixels; L1: mean "
              "|pred - ref| (the reference's units), AbsRel: mean |pred - ref| / ref, δ<1.25: share of pixels with "
              "max(pred/ref, ref/pred) < 1.25; valid: 0 < reference < max depth (against the dense model, also where "
              "the truth has depth). `merged`: share of patches merged."]
    groups = list(dict.fromkeys(r["group"] for r in rows))
    for group in groups:
        in_group = [r for r in rows if r["group"] == group]
        lines += _headline(in_group, group)
        if _finite(in_group, "groups_valid"):
            lines += by_kind_table(in_group, group)
    for group in groups:
        in_group = [r for r in rows if r["group"] == group]
        for ref, what in REFERENCES.items():
            if _finite(in_group, f"{ref}_l1_all"):
                lines += ["", f"## group {group}: {what}", "", *_details(in_group, ref)]
    lines += ["", "## what each scorer costs per segment", "", *_cost_table(rows)]
    write_atomic(path, "\n".join(lines) + "\n")


def _cost_table(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """One row per scorer and group: its GFLOPs (counted, elementwise work by hand) and time per segment, beside
    the dense teacher's time; an oracle's leaves out the dense run it reads."""
    first: dict[tuple[str, str], Mapping[str, Any]] = {}
    for row in rows:
        first.setdefault((row["scorer"], row["group"]), row)
    return markdown_table(["scorer", "group", "scorer GFLOPs", "scorer ms", "dense teacher ms"], (
        [scorer_title(scorer), group, _figure(r["scorer_gflops"], ".4f"), _figure(r["scorer_ms"], ".1f"),
         _figure(r["dense_ms"], ".1f")]
        for (scorer, group), r in first.items()
    ))
