"""The one command-line dialect of the come-* commands: how a shared knob is spelt and parsed, and the generator
that makes a command's flags from its settings dataclass.

A command describes what it is asked to do as one dataclass; each field that is a flag carries its help, name
and parser in its metadata (`flag`, or one of the knob factories below), and `add_flags` / `settings_from` turn
the class into argparse (or jsonargparse) arguments and the parsed arguments back into an instance. Every
default is the field's.

The spelling (docs/design.md, "Command line"): a list is the values after one flag, space-separated
(`--ratios 0.3 0.5`, `--group 3x3 2x2`, `--seeds 0 1`, `--layer 6 9`); a merge group `AxB`; an image size `HxW`
(one number: a square); a device `auto` (this process's GPU when there is one, else the CPU), `cpu`, `cuda`,
`cuda:N`; a layer 1-based; a layout one of the sources' registry. Older spellings (comma lists, come-masks'
`--p P` and `--image-size H W`) still parse, each with a FutureWarning naming the new one (`upgrade_argv`).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import re
import warnings
from collections.abc import Callable, Iterable, Sequence
from typing import Any, NoReturn, TypeVar

from come_distill.common.errors import DEBUG_ENV, DEBUG_FLAG, UsageError
from come_distill.common.values import check_ratio

__all__ = [
    "REMOVED_IN", "BadValue", "CommandParser", "TwoLineErrors", "add_debug", "add_flags", "count", "device",
    "field_default", "flag", "flag_field",
    "flag_name", "format_group", "format_image_size", "group", "groups", "image_size", "layer", "layers", "layout",
    "on_off", "parse_group", "parse_image_size", "parse_ratio", "parse_seed", "ratios", "renamed", "seed", "seeds",
    "settings_from", "unique", "upgrade_argv",
]

REMOVED_IN = "0.3.0"
"""The release that drops the old spellings `upgrade_argv` still accepts."""

T = TypeVar("T")
Rewrite = Callable[[list[str]], list[str]]


class BadValue(UsageError, argparse.ArgumentTypeError):
    """A flag's value that does not parse: argparse shows it as `argument --flag: MESSAGE`, other callers catch
    the ValueError."""


# -- values: text (or a config file's value) -> typed value, checked once -----------------------------------------

def parse_group(text: str | Sequence[int]) -> tuple[int, int]:
    """`3x3` (in a config file also `[3, 3]` or a list of two) -> (3, 3): a merge group of g_h x g_w patches."""
    if isinstance(text, (list, tuple)):
        text = "[" + ", ".join(map(str, text)) + "]"
    match = re.fullmatch(r"\s*\[?\s*(\d+)\s*[x,]\s*(\d+)\s*\]?\s*", str(text))
    if not match or min(int(match[1]), int(match[2])) < 1:
        raise BadValue(f"group {text!r} is not of the form AxB (e.g. 3x3)")
    return int(match[1]), int(match[2])


def format_group(group: Sequence[int]) -> str:
    """(3, 3) -> `3x3`."""
    return f"{group[0]}x{group[1]}"


def parse_ratio(text: str | float) -> float:
    """A merge ratio p in [0, 1] (`common.values.check_ratio`)."""
    try:
        return check_ratio(float(text))
    except ValueError:
        raise BadValue(f"merge ratio {text!r} is not a number in [0, 1] (list several after one --ratios, "
                       "space-separated)") from None


def parse_image_size(text: str | int | Sequence[int]) -> tuple[int, int]:
    """`294x518` (HxW) or `518` (a square); in a config file also 518 or [294, 518]."""
    if isinstance(text, (list, tuple)) and len(text) == 2:
        text = "x".join(map(str, text))
    match = re.fullmatch(r"\s*(\d+)(?:\s*[x,]\s*(\d+))?\s*", str(text))
    if not match or int(match[1]) < 1 or int(match[2] or 1) < 1:
        raise BadValue(f"{text!r} is not an image size such as 518 or 294x518 (HxW)")
    return int(match[1]), int(match[2] or match[1])


def format_image_size(size: Sequence[int]) -> str:
    """(294, 518) -> `294x518`."""
    return f"{size[0]}x{size[1]}"


def count(low: int) -> Callable[[str | int], int]:
    """A parser of a whole number of at least `low`."""
    def parse(text: str | int) -> int:
        try:
            value = int(text)
        except ValueError:
            raise BadValue(f"{text!r} is not a whole number") from None
        if value < low:
            raise BadValue(f"must be at least {low}, got {value}")
        return value
    return parse


SEED_MAX = 2**32 - 1
"""The largest seed numpy's generators and Lightning's seed_everything take (the smallest is 0)."""


def parse_seed(text: str | int) -> int:
    """A seed: a whole number in [0, 2**32 - 1], refused where it enters (a run seeded with -1 fails only once it
    has started)."""
    value = count(0)(text)
    if value > SEED_MAX:
        raise BadValue(f"seed {value} is above {SEED_MAX}, the largest numpy and Lightning take")
    return value


def on_off(text: str | bool) -> bool:
    """`on` / `off` -> True / False."""
    if isinstance(text, bool) or text in ("on", "off"):
        return text is True or text == "on"
    raise BadValue(f"{text!r} is neither on nor off")


# -- the generator: a settings dataclass <-> flags -----------------------------------------------------------------

def flag(help: str | None = None, name: str | None = None, env: str | None = None, *,
         convert: Callable[[Any], Any] | None = None, legacy: Sequence[Rewrite] = (), **options: Any) -> dict[str, Any]:
    """Field metadata that makes the field a flag: its `help`, its `name` when it is not `--field-name`, an
    environment variable that overrides the default (`env`, as torchrun sets RANK), what the parsed value becomes
    in the settings (`convert`, e.g. a list to a sorted tuple), the old spellings still accepted (`legacy`, see
    `upgrade_argv`) and argparse's `options` (type, nargs, choices, metavar, ...)."""
    return {"cli": {"help": help, "name": name, "env": env, "convert": convert, "legacy": tuple(legacy),
                    "options": options}}


def flag_field(help: str | None = None, name: str | None = None, *, default: Any = dataclasses.MISSING,
               **options: Any) -> Any:
    """A dataclass field that is a flag (`flag`'s arguments); without a `default` it is a required flag."""
    return _field(default, flag(help, name, **options))


def _cli(field: dataclasses.Field) -> dict[str, Any] | None:
    return field.metadata.get("cli")


def flag_name(field: dataclasses.Field) -> str:
    """The flag of a field: its metadata's name, else `--` and the field name with dashes."""
    return field.metadata["cli"]["name"] or "--" + field.name.replace("_", "-")


def field_default(field: dataclasses.Field) -> Any:
    """The field's default (None when it has none), or its environment variable's value when that is set."""
    if field.default is not dataclasses.MISSING:
        default = field.default
    elif field.default_factory is not dataclasses.MISSING:
        default = field.default_factory()
    else:
        default = None
    env = field.metadata["cli"]["env"]
    return type(default)(os.environ[env]) if env and env in os.environ else default


def _flag_fields(settings: type) -> list[dataclasses.Field]:
    return [f for f in dataclasses.fields(settings) if _cli(f) is not None]


def add_flags(parser: argparse.ArgumentParser, settings: type, exclude: Iterable[str] = (),
              optional: Iterable[str] = ()) -> None:
    """One argument per flag field of the dataclass `settings` (but `exclude`), with the field's default; a field
    without a default is a required flag unless `optional` names it (the command then says when it is needed).
    Works for argparse and jsonargparse parsers alike."""
    skipped, optional = set(exclude), set(optional)
    for f in _flag_fields(settings):
        if f.name in skipped:
            continue
        meta = f.metadata["cli"]
        options = dict(meta["options"])
        if options.get("action") not in ("store_true", "store_false") and "choices" not in options:
            options.setdefault("metavar", flag_name(f).removeprefix("--").replace("-", "_").upper())
        default = field_default(f)
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING and default is None
        required = required and f.name not in optional
        if required:
            options["required"] = True
        elif isinstance(default, tuple):  # jsonargparse fills a list default in place; argparse takes either
            default = list(default)
        parser.add_argument(flag_name(f), dest=f.name, default=None if required else default, help=meta["help"],
                            **options)


def settings_from(settings: type[T], args: Any, exclude: Iterable[str] = (), **values: Any) -> T:
    """The `settings` dataclass from parsed `args` (each flag field through its `convert`), plus `values` for the
    fields given otherwise (and those in `exclude`)."""
    skipped = set(exclude) | set(values)
    for f in _flag_fields(settings):
        if f.name not in skipped:
            value = getattr(args, f.name)
            convert = f.metadata["cli"]["convert"]
            values[f.name] = convert(value) if convert is not None and value is not None else value
    return settings(**values)


def add_debug(parser: argparse.ArgumentParser) -> None:
    """`--debug`, which every command takes (`common.errors.run_command` acts on it)."""
    parser.add_argument(DEBUG_FLAG, action="store_true", help=f"show the traceback of an error (also {DEBUG_ENV}=1)")


class TwoLineErrors:
    """A parser whose refusals end as every other error of a command does (`common.errors.run_command`): two lines
    on stderr, exit 2, without argparse's usage block (``--help`` shows that). Mixed into argparse's and
    jsonargparse's ``ArgumentParser``."""

    prog: str

    def error(self, message: str, *args: Any, **kwargs: Any) -> NoReturn:
        raise UsageError(f"{message} ({self.prog} --help lists the flags)")


class CommandParser(TwoLineErrors, argparse.ArgumentParser):
    """argparse's parser with :class:`TwoLineErrors`: every come-* command's but come-cache's (jsonargparse, for
    ``--config``) and come-train's (LightningCLI)."""


def command_parser(prog: str, doc: str, settings: type) -> argparse.ArgumentParser:
    """A command's parser made from its settings: ``doc``'s first paragraph as the description and the rest as the
    epilog (as written), one flag per field of the dataclass ``settings`` (`add_flags`), and --debug."""
    summary, details = doc.split("\n\n", 1)
    parser = CommandParser(prog=prog, description=summary, epilog=details,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
    add_flags(parser, settings)
    add_debug(parser)
    return parser


# -- old spellings ----------------------------------------------------------------------------------------------------

def _deprecated(old: str, new: str) -> None:
    warnings.warn(f"{old} is deprecated and goes in {REMOVED_IN}: write {new}", FutureWarning, stacklevel=4)


def _is_value(token: str) -> bool:
    """A token that is a flag's value, not the next flag (negative numbers are values)."""
    return not token.startswith("-") or re.fullmatch(r"-\d[\d.,]*", token) is not None


def _occurrences(argv: list[str], name: str) -> Iterable[tuple[int, int]]:
    """(start, stop) of each `name VALUE...` in argv, `name=VALUE` split into two tokens first (in place); stops at
    `--`."""
    i = 0
    while i < len(argv) and argv[i] != "--":
        if argv[i].startswith(name + "="):
            argv[i : i + 1] = [name, argv[i].partition("=")[2]]
        if argv[i] == name:
            stop = i + 1
            while stop < len(argv) and _is_value(argv[stop]):
                stop += 1
            yield i, stop
            i = stop
        else:
            i += 1


def comma_lists(name: str) -> Rewrite:
    """`NAME 0.2,0.3` (the old come-sweep spelling) -> `NAME 0.2 0.3`, with a FutureWarning."""
    def rewrite(argv: list[str]) -> list[str]:
        argv = list(argv)
        for start, stop in reversed(list(_occurrences(argv, name))):  # from the end: the earlier positions stay
            values = argv[start + 1 : stop]
            split = [piece for value in values for piece in _split_outside_brackets(value)]
            if any("," in value for value in values):  # an empty value is refused by the flag, not warned about
                _deprecated(f"{name} {' '.join(values)} (commas)", f"{name} {' '.join(split)}")
                argv[start + 1 : stop] = split
        return argv
    return rewrite


def _split_outside_brackets(value: str) -> list[str]:
    pieces, depth, start = [], 0, 0
    for i, char in enumerate(value):
        depth += (char == "[") - (char == "]")
        if char == "," and depth == 0:
            pieces.append(value[start:i])
            start = i + 1
    pieces.append(value[start:])
    return [p.strip() for p in pieces if p.strip()]


def renamed(old: str, new: str) -> Rewrite:
    """The flag `old` (e.g. come-masks' `--p`) -> `new`, with a FutureWarning."""
    def rewrite(argv: list[str]) -> list[str]:
        argv = list(argv)
        for start, stop in list(_occurrences(argv, old)):
            _deprecated(f"{old} {' '.join(argv[start + 1 : stop])}", f"{new} {' '.join(argv[start + 1 : stop])}")
            argv[start] = new
        return argv
    return rewrite


def _two_numbers(name: str) -> Rewrite:
    """`--image-size H W` (the old come-masks spelling) -> `--image-size HxW`, with a FutureWarning."""
    def rewrite(argv: list[str]) -> list[str]:
        argv = list(argv)
        for start, stop in reversed(list(_occurrences(argv, name))):
            values = argv[start + 1 : stop]
            if len(values) >= 2 and values[0].isdigit() and values[1].isdigit():
                _deprecated(f"{name} {values[0]} {values[1]}", f"{name} {values[0]}x{values[1]}")
                argv[start + 1 : start + 3] = [f"{values[0]}x{values[1]}"]
        return argv
    return rewrite


def upgrade_argv(argv: Sequence[str], *settings: type) -> list[str]:
    """`argv` with every old spelling the flag fields of `settings` still accept rewritten to the current one,
    each with a FutureWarning naming it; what is already current is left as it is."""
    argv = list(argv)
    for cls in settings:
        for f in _flag_fields(cls):
            for rewrite in f.metadata["cli"]["legacy"]:
                argv = rewrite(argv)
    return argv


# -- the shared knobs: one factory each, a dataclass field spelt the same in every command ----------------------------

def _field(default: Any, metadata: dict[str, Any]) -> Any:
    if default is dataclasses.MISSING:
        return dataclasses.field(metadata=metadata)
    if isinstance(default, (list, dict, set)):
        return dataclasses.field(default_factory=lambda: type(default)(default), metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


def unique(values: Iterable[T]) -> tuple[T, ...]:
    """The values in their order, each once (a list flag's `convert`)."""
    return tuple(dict.fromkeys(values))


def ratios(default: Sequence[float] | None, help: str = "merge ratios p, each in [0, 1]",
           legacy: Sequence[Rewrite] = ()) -> Any:
    """`--ratios P [P ...]`: merge ratios, each in [0, 1], kept sorted and once each."""
    return _field(None if default is None else tuple(default), flag(
        help, "--ratios", type=parse_ratio, nargs="+", metavar="P", convert=lambda v: tuple(sorted(set(v))),
        legacy=(comma_lists("--ratios"), *legacy)))


def group(default: tuple[int, int] = (3, 3), help: str | None = None) -> Any:
    """`--group AxB`: one merge group of g_h x g_w patches."""
    return _field(default, flag(help or f"merge group size AxB (default {format_group(default)})", "--group",
                                type=parse_group, metavar="AxB"))


def groups(default: Sequence[tuple[int, int]] | None = ((3, 3),), help: str | None = None) -> Any:
    """`--group AxB [AxB ...]`: merge groups, each once."""
    shown = "" if not default else f" (default {' '.join(map(format_group, default))})"
    return _field(None if default is None else tuple(default), flag(
        help or f"merge group sizes AxB{shown}", "--group", type=parse_group, nargs="+", metavar="AxB",
        convert=unique, legacy=(comma_lists("--group"),)))


def device(help: str = "auto (this process's GPU when there is one, else the CPU), cpu, cuda, cuda:1, ...") -> Any:
    """`--device DEVICE`, default `auto`; resolved by `common.devices.resolve_device` where it is used."""
    return _field("auto", flag(help, "--device", metavar="DEVICE"))


def layout(layouts: Sequence[str], help: str = "dataset layout (default: detected from the folder)") -> Any:
    """`--layout`: one of the sources' registry (`sources.datasets.LAYOUTS`, passed in: common imports no stage)."""
    return _field(None, flag(help, "--layout", choices=list(layouts)))


def image_size(help: str = "HxW (multiples of the patch size), or one number for a square",
               legacy: bool = False) -> Any:
    """`--image-size HxW`; `legacy`: the old `--image-size H W` (come-masks) still parses, with a warning."""
    return _field(None, flag(help, "--image-size", type=parse_image_size, metavar="HxW",
                             legacy=(_two_numbers("--image-size"),) if legacy else ()))


def layer(help: str = "encoder layer, 1-based (layer L is the output of block L)") -> Any:
    """`--layer L`: one 1-based encoder layer (checked against the teacher by `common.values.check_layers`)."""
    return _field(None, flag(help, "--layer", type=int, metavar="L"))


def layers(default: Sequence[int], help: str = "encoder layer(s), 1-based") -> Any:
    """`--layer L [L ...]`: 1-based encoder layers."""
    return _field(tuple(default), flag(help, "--layer", type=int, nargs="+", metavar="L"))


def seed(default: int = 0, help: str = "seed") -> Any:
    """`--seed N`, N in [0, 2**32 - 1]."""
    return _field(default, flag(help, "--seed", type=parse_seed, metavar="N"))


def seeds(default: Sequence[int] | None, help: str = "seeds") -> Any:
    """`--seeds N [N ...]`, each in [0, 2**32 - 1], as given (a sweep refuses a seed named twice)."""
    return _field(None if default is None else tuple(default), flag(
        help, "--seeds", type=parse_seed, nargs="+", metavar="N", convert=tuple, legacy=(comma_lists("--seeds"),)))
