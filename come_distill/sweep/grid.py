"""Sweep specs: grid parsing, expansion into runs, and their check against `come-train`'s own parser."""

from __future__ import annotations

import difflib
import hashlib
import itertools
import json
from argparse import ArgumentError
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import yaml
from jsonargparse import Namespace
from lightning.pytorch.cli import LightningArgumentParser

from come_distill.cache.remote import is_url
from come_distill.common.cli import format_group, parse_group, parse_ratio, parse_seed
from come_distill.common.configs import resolve_config_args
from come_distill.training.cli import DistillCLI, come_train

__all__ = [
    "GROUP_KEY",
    "Run",
    "SweepError",
    "SweepSpec",
    "check_runs",
    "expand",
    "fingerprint",
    "load_spec",
    "parse_grid",
    "split_values",
]

GROUP_KEY = "model.group"
"""The evaluation knob that `AxB` values (2x2, 3x3, ...) spell."""

QUIET = ("--trainer.enable_progress_bar", "false")
"""What every run gets after its config: logs without progress bars (an override may turn them back on)."""

SPEC_KEYS = ("config", "grid", "seeds", "overrides", "eval_grid", "ratios", "out")
"""Top-level keys of a sweep YAML (configs/sweeps/*.yaml)."""


class SweepError(ValueError):
    """A sweep that cannot start: a bad spec, an unknown grid key, a value the config rejects, stale results."""


def split_values(text: str) -> list[str]:
    """Split `a,b,[1,2]` at the commas outside brackets and braces."""
    values, depth, start = [], 0, 0
    for i, char in enumerate(text):
        depth += (char in "[{") - (char in "]}")
        if char == "," and depth == 0:
            values.append(text[start:i].strip())
            start = i + 1
    values.append(text[start:].strip())
    if any(not v for v in values):
        raise SweepError(f"empty value in {text!r}")
    return values


def cli_value(key: str, value: Any) -> str:
    """A value as come-train's command line spells it: strings as given (groups `AxB` as lists), others as JSON."""
    if key == GROUP_KEY:
        return json.dumps(list(parse_group(value if isinstance(value, str) else json.dumps(value))))
    return value if isinstance(value, str) else json.dumps(value)


def display_value(key: str, value: str) -> str:
    """A value as run names and tables show it: groups as `AxB`, no path separators."""
    return format_group(json.loads(value)) if key == GROUP_KEY else value.replace("/", "_")


def parse_grid(entries: list[str]) -> dict[str, list[str]]:
    """`["data.layer=6,9", "model.loss=ranking,mse"]` -> {key: values}; a repeated key takes the last entry."""
    grid: dict[str, list[str]] = {}
    for entry in entries:
        key, sep, values = entry.partition("=")
        if not sep or not key.strip():
            raise SweepError(f"--grid {entry!r}: expected KEY=V1,V2,... (e.g. data.layer=6,9,12)")
        key = key.strip().removeprefix("--")
        grid[key] = [cli_value(key, v) for v in split_values(values)]
    return grid


@dataclass
class SweepSpec:
    """What to sweep: a come-train config, grid keys and values, seeds and the overrides every run gets."""

    config: str | None = None
    grid: dict[str, list[str]] = field(default_factory=dict)
    seeds: list[int] = field(default_factory=lambda: [0])
    overrides: list[str] = field(default_factory=list)
    eval_groups: list[tuple[int, int]] = field(default_factory=list)
    ratios: tuple[float, ...] | None = None
    out: Path | None = None


def _as_list(value: Any) -> list[Any]:
    """A YAML scalar, `a,b` string or list -> list."""
    if isinstance(value, list):
        return value
    return split_values(value) if isinstance(value, str) else [value]


def _values(path: Path, key: str, parse: Any, values: list[Any]) -> list[Any]:
    """A sweep file's list under `key`, each value through the flag's own parser (`--seeds`, `--ratios`)."""
    try:
        return [parse(v) for v in values]
    except ValueError as err:
        raise SweepError(f"{path}: {key}: {err}") from None


def load_spec(path: Path | str) -> SweepSpec:
    """Read a sweep YAML: `config`, `grid` {key: values}, `seeds`, `overrides` {key: value}, `eval_grid`, `ratios`, `out`."""
    path = Path(path)
    data = yaml.safe_load(path.read_text()) or {}
    unknown = sorted(set(data) - set(SPEC_KEYS))
    if unknown:
        raise SweepError(f"{path}: unknown keys {unknown}; a sweep file has {list(SPEC_KEYS)}")
    eval_grid = data.get("eval_grid") or {}
    if set(eval_grid) - {GROUP_KEY}:
        raise SweepError(f"{path}: eval_grid takes only {GROUP_KEY} (merge ratios: `ratios`)")
    return SweepSpec(
        config=data.get("config"),
        grid={k: [cli_value(k, v) for v in _as_list(vs)] for k, vs in (data.get("grid") or {}).items()},
        seeds=_values(path, "seeds", parse_seed, _as_list(data.get("seeds", [0]))),
        overrides=[x for k, v in (data.get("overrides") or {}).items() for x in (f"--{k}", cli_value(k, v))],
        eval_groups=[parse_group(str(g)) for g in _as_list(eval_grid.get(GROUP_KEY, []))],
        ratios=tuple(_values(path, "ratios", parse_ratio, _as_list(data["ratios"]))) if data.get("ratios") else None,
        out=Path(data["out"]) if data.get("out") else None,
    )


@dataclass(frozen=True)
class Run:
    """One grid point and seed: its come-train arguments (no subcommand) and its own directory."""

    name: str
    variant: str
    values: dict[str, str]
    seed: int
    args: list[str]
    dir: Path
    settings: dict[str, Any] = field(default_factory=dict)
    fingerprint: str = ""

    def to_json(self) -> dict[str, Any]:
        """The run as sweep.json stores it."""
        return {k: str(v) if isinstance(v, Path) else v for k, v in self.__dict__.items()}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Run:
        """Inverse of :meth:`to_json`."""
        return cls(**{**data, "dir": Path(data["dir"])})


SWEEP_KEYS = ("seed_everything", "data.seed", "trainer.default_root_dir")
"""come-train options the sweep sets for every run itself (its seed and its directory)."""


def _check_own_keys(spec: SweepSpec) -> None:
    """Refuse grid or override keys that the sweep's own arguments would override silently."""
    own = [k for k in [*spec.grid, *_option_keys(spec.overrides)] if k in SWEEP_KEYS]
    if own:
        raise SweepError(f"{', '.join(sorted(set(own)))}: the sweep sets these for every run itself; "
                         "use --seeds for seeds and --out for where runs go")


def _check_distinct(runs: list[Run]) -> None:
    """Refuse two runs of one name: they would run into the same directory (a value or seed given twice)."""
    names = [run.name for run in runs]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise SweepError(f"runs {', '.join(twice)} occur more than once (a grid value or seed given twice?); "
                         "each run needs its own directory")


def expand(spec: SweepSpec, out: Path) -> list[Run]:
    """Every grid point x seed, in grid order; later arguments win (config < overrides < grid < seed, run dir)."""
    _check_own_keys(spec)
    keys = list(spec.grid)
    runs = []
    for combo in itertools.product(*spec.grid.values()):
        values = dict(zip(keys, combo))
        shown = {k: display_value(k, v) for k, v in values.items()}
        variant = ",".join(f"{k}={v}" for k, v in shown.items()) or "base"
        config = values.get("config", spec.config)
        grid_args = [x for k, v in values.items() if k != "config" for x in (f"--{k}", v)]
        for seed in spec.seeds:
            name = f"{variant},seed={seed}" if keys else f"seed={seed}"
            run_dir = out / "runs" / name
            seed_args = ["--seed_everything", str(seed), "--data.seed", str(seed)]
            run_args = [*spec.overrides, *grid_args, *seed_args, "--trainer.default_root_dir", str(run_dir)]
            args = [*(["--config", config] if config else []), *QUIET, *run_args]
            runs.append(Run(name, variant, shown, seed, args, run_dir))
    _check_distinct(runs)
    return runs


class ParserOnly(DistillCLI):
    """DistillCLI that builds come-train's parser and stops: nothing parsed, seeded or instantiated."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, run=False, **kwargs)

    def init_parser(self, **kwargs: Any) -> LightningArgumentParser:
        """Errors raise ArgumentError instead of exiting."""
        return super().init_parser(exit_on_error=False, **kwargs)

    def parse_arguments(self, parser: LightningArgumentParser, args: Any) -> None:
        """Parse nothing: the sweep parses each run's arguments itself."""
        self.config = Namespace(seed_everything=False)

    def instantiate_classes(self) -> None:
        """Instantiate nothing."""


def build_parser() -> LightningArgumentParser:
    """come-train's argument parser (what `fit` parses, less `ckpt_path`), built by LightningCLI itself."""
    return come_train(cli_class=ParserOnly).parser


def _option_keys(args: list[str]) -> list[str]:
    """The keys of the `--key value` / `--key=value` options in `args`."""
    return [a[2:].partition("=")[0] for a in args if a.startswith("--")]


def _check_keys(keys: list[str], known: set[str], where: str) -> None:
    """Raise on the first key come-train does not have, naming its close matches."""
    for key in keys:
        if key in known or any(key.startswith(k + ".") or k.startswith(key + ".") for k in known):
            continue
        close = difflib.get_close_matches(key, sorted(known), n=4, cutoff=0.6)
        hint = f"; did you mean {', '.join(close)}?" if close else "; see `come-train fit --help`"
        raise SweepError(f"unknown {where} key {key!r}: come-train has no such option{hint}")


def fingerprint(parser: LightningArgumentParser, cfg: Namespace) -> str:
    """sha256 of a run's fully resolved come-train configuration: its YAML and every override merged, so an
    edited config file changes it while the arguments stay the same."""
    resolved = cfg.clone()
    resolved.pop("config", None)  # where the YAML was read from; its content is in the other keys
    return hashlib.sha256(parser.dump(resolved, format="json", skip_validation=True).encode()).hexdigest()


def check_runs(runs: list[Run], grid_keys: list[str]) -> list[Run]:
    """Parse every run's arguments with come-train's parser (keys and value types); return them with settings.

    Settings are what the sweep reads back from the parsed config: cache, layer, target, loss, group, ratios;
    the fingerprint is that of the whole resolved config.
    """
    parser = build_parser()
    known = set(parser.get_defaults().keys()) | {"config"}
    _check_keys(grid_keys, known, "grid")
    _check_keys(_option_keys(runs[0].args) if runs else [], known, "override")
    checked = []
    for run in runs:
        try:
            cfg = parser.parse_args(resolve_config_args(run.args))  # `--config tiny`, as come-train resolves it
        except ArgumentError as err:
            raise SweepError(f"grid point {run.variant}: {err}") from None
        settings = {
            "cache_dir": cache_location(cfg.data.cache_dir),
            "layer": cfg.data.layer,
            "target": cfg.data.target,
            "loss": cfg.model.loss,
            "group": list(cfg.model.group),
            "merge_ratios": [float(p) for p in cfg.model.merge_ratios],
        }
        checked.append(replace(run, settings=settings, fingerprint=fingerprint(parser, cfg)))
    return checked


def cache_location(cache_dir: str | Path) -> str:
    """A run's cache as the sweep records it: a URL as given (s3://, http://), a path made absolute."""
    return str(cache_dir) if is_url(cache_dir) else str(Path(cache_dir).resolve())
