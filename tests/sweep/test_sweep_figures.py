"""A sweep's figures say what they draw: iou_vs_p.png's baselines each drawn their own way and named as every table
names them, its bars over what the caption says (seeds, or one seed's test segments); loss_curves.png smoothed
with the run-sized EMA. Read from the sidecars and from the drawn artists themselves (no training: the entries and
loss records are written here)."""

from __future__ import annotations

import itertools
import json

import pytest
from matplotlib.colors import to_hex

from come_distill.evaluation.metrics import iou_key
from come_distill.evaluation.scorers import BASELINES, scorer_label
from come_distill.sweep import plots
from come_distill.sweep.aggregate import Entry
from come_distill.sweep.curves import SMOOTHING_SHARE, ema, ema_weight
from come_distill.sweep.grid import Run
from come_distill.training.loss_record import LOSS_RECORD

from recomputed import student_t

RATIOS = (0.3, 0.5, 0.7)
GROUP = "3x3"


def metrics(base: float, ci: float | None = None) -> dict[str, float]:
    """A run's test metrics (with MergeMaskIoU's interval over segments when `ci`)."""
    out = {iou_key(p): base + 0.1 * p for p in RATIOS}
    out |= {"iou_mean": base + 0.05, "spearman": base - 0.2}
    if ci is not None:
        out |= {f"{iou_key(p)}_ci_{side}": out[iou_key(p)] + sign * ci for p in RATIOS
                for side, sign in (("low", -1), ("high", 1))}
    return out


def run(tmp_path, variant: str, seed: int, loss: str = "ranking") -> Run:
    return Run(f"{variant},seed={seed}", variant, {}, seed, [], tmp_path / f"{variant},seed={seed}", {"loss": loss})


@pytest.fixture
def drawn(tmp_path, monkeypatch):
    """The figures' own Figure objects, kept as save_figure is given them."""
    figures = {}
    real = plots.save_figure

    def keep(fig, path, sidecar=None):
        figures[path.name] = fig
        real(fig, path, sidecar)

    monkeypatch.setattr(plots, "save_figure", keep)
    return figures


def test_iou_vs_p_baselines_are_told_apart_and_bars_say_what_they_are_over(tmp_path, drawn):
    seeds = [0.5, 0.6, 0.8]
    entries = [Entry(run(tmp_path, "three seeds", s), GROUP, metrics(v), {}) for s, v in enumerate(seeds)]
    entries.append(Entry(run(tmp_path, "one seed", 0), GROUP, metrics(0.4, ci=0.05), {}))
    labels = [scorer_label(name) for name in BASELINES]
    labels += [f"{label} (layer 6)" for label in labels[1:5]]  # feature baselines at a second layer
    baselines = {label: {GROUP: metrics(0.1 + 0.05 * j)} for j, label in enumerate(labels)}
    path = tmp_path / "iou_vs_p.png"
    plots.plot_iou_vs_p(path, "sweep", entries, baselines, [GROUP], RATIOS)
    sidecar = json.loads(path.with_suffix(".json").read_text())
    lines = {line["label"]: line for line in sidecar["panels"][0]["lines"]}

    many, one = lines["three seeds (n=3)"], lines["one seed (n=1)"]
    assert many["bars_over"] == "3 seeds" and one["bars_over"] == "test segments"
    assert sidecar["bars"] == ("Bars: 95% interval (Student t, clipped to [0, 1]) over 3 seeds (a one-seed variant: "
                               "over its test segments); baselines: one evaluation of the test split, no bars")
    for p, bar in zip(RATIOS, many["yerr"]):  # over the seeds, by scipy's t
        _, low, high = student_t([v + 0.1 * p for v in seeds], (0.0, 1.0))
        assert bar == pytest.approx([low, high])
    assert one["yerr"] == [pytest.approx([0.4 + 0.1 * p - 0.05, 0.4 + 0.1 * p + 0.05]) for p in RATIOS]

    drawn_baselines = [lines[f"baseline: {label}"] for label in labels]
    assert len(lines) == 2 + len(labels)
    styles = [(b["linestyle"], b["marker"], b["color"]) for b in drawn_baselines]
    for j, k in itertools.combinations(range(len(styles)), 2):  # any two told apart by two of the three
        assert sum(a != b for a, b in zip(styles[j], styles[k])) >= 2, (labels[j], labels[k])
    assert {s[0] for s in styles} == {"--", ":", "-."} and len({s[2] for s in styles}) == 8  # not all grey dashed
    assert all(b["yerr"] is None for b in drawn_baselines)

    fig = drawn["iou_vs_p.png"]
    artists = {line.get_label(): line for line in fig.axes[0].get_lines()}
    for b in drawn_baselines:  # the lines drawn are the ones the sidecar names, styled as it says
        line = artists[b["label"]]
        assert (line.get_marker(), to_hex(line.get_color())) == (b["marker"], b["color"])
        assert line.get_linestyle() != "-" and line.get_ydata().tolist() == pytest.approx(b["y"])
    assert len({(artists[b["label"]].get_linestyle(), artists[b["label"]].get_marker(),
                 artists[b["label"]].get_color()) for b in drawn_baselines}) == len(labels)
    assert fig.get_supxlabel() == sidecar["bars"]
    legend = [text.get_text() for text in fig.axes[0].get_legend().get_texts()]
    assert legend[:2] == ["three seeds (n=3)", "one seed (n=1)"] and legend[2:] == [f"baseline: {x}" for x in labels]


def test_loss_curves_take_the_ema_sized_to_the_run(tmp_path, drawn):
    steps = 300
    runs = []
    for seed in (0, 1):
        r = run(tmp_path, "ranking", seed)
        r.dir.mkdir(parents=True)
        rows = "".join(f"{step},{steps - step + seed}\n" for step in range(steps))  # a falling ramp
        (r.dir / LOSS_RECORD).write_text("step,loss\n" + rows)
        runs.append(r)
    path = tmp_path / "loss_curves.png"
    plots.plot_loss_curves(path, "sweep", runs)
    panel = json.loads(path.with_suffix(".json").read_text())["panels"][0]
    assert panel["ylabel"] == f"train/loss (debiased EMA, window {SMOOTHING_SHARE:.0%} of each run)"
    (line,) = panel["lines"]
    weight = ema_weight(steps)
    assert weight == pytest.approx(1 - 1 / 15)
    mean = [(ema([float(steps - s) for s in range(steps)], weight)[i] + ema([float(steps - s + 1) for s in
             range(steps)], weight)[i]) / 2 for i in range(steps)]
    assert line["label"] == "ranking (n=2)" and line["y"] == pytest.approx(mean)
    assert line["y"][-1] - (1.5) <= SMOOTHING_SHARE * steps  # ends within 5% of the run of the data's end
    smoothed = next(a for a in drawn["loss_curves.png"].axes[0].get_lines() if a.get_label() == "ranking (n=2)")
    assert smoothed.get_ydata().tolist() == pytest.approx(line["y"])


def test_a_numeric_grid_key_gets_iou_against_its_values(tmp_path, drawn):
    assert plots.numeric_key({"data.train_fraction": [0.0625, 0.25, 1.0]}) == "data.train_fraction"
    assert plots.numeric_key({"data.train_fraction": [0.25, 1.0]}) is None  # two points are not a curve
    assert plots.numeric_key({"model.loss": ["ranking", "mse", "x"]}) is None
    assert plots.numeric_key({"a": [1, 2, 3], "b": [1, 2, 3]}) is None
    assert plots.value_figure_name("data.train_fraction") == "iou_vs_train_fraction.png"
    fractions = {"1.0": (0.8, 0.82), "0.0625": (0.5, 0.6), "0.25": (0.7, 0.71)}  # out of order on purpose
    entries = [Entry(Run(f"f={f},seed={s}", f"f={f}", {"data.train_fraction": f}, s, [], tmp_path, {}), GROUP,
                     metrics(v), {}) for f, values in fractions.items() for s, v in enumerate(values)]
    baselines = {scorer_label("random"): {GROUP: metrics(0.1)}, scorer_label("tome"): {GROUP: metrics(0.2)}}
    path = tmp_path / "iou_vs_train_fraction.png"
    plots.plot_iou_vs_value(path, "sweep", entries, baselines, "data.train_fraction", [GROUP], RATIOS)
    panel = json.loads(path.with_suffix(".json").read_text())["panels"][0]
    lines = {line["label"]: line for line in panel["lines"]}
    assert list(lines) == ["IoU@0.3", "IoU@0.5", "mean IoU"]
    for label, key in (("IoU@0.3", iou_key(0.3)), ("mean IoU", "iou_mean")):
        assert lines[label]["x"] == [0.0625, 0.25, 1.0]
        for x, y, bar in zip(lines[label]["x"], lines[label]["y"], lines[label]["yerr"]):
            seeds = [metrics(v)[key] for v in fractions[str(x)]]
            mean, low, high = student_t(seeds, (0.0, 1.0))
            assert y == pytest.approx(mean) and bar == pytest.approx([low, high])
    assert {r["label"]: r["y"] for r in panel["references"]} == pytest.approx(
        {"random scores (IoU@0.3)": metrics(0.1)[iou_key(0.3)], "random scores (IoU@0.5)": metrics(0.1)[iou_key(0.5)],
         "random scores (mean IoU)": metrics(0.1)["iou_mean"]})
    assert panel["xlabel"] == "data.train_fraction" and drawn[path.name].axes[0].get_xscale() == "log"
