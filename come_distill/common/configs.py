"""The come-train and sweep configs that ship with the package, found by name (`--config vggt`) or by path.

`come_distill/configs` is a link to the checkout's `configs/` and is package data in the wheel, so a name
resolves the same way in a checkout, an editable install and a plain `pip install`.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["CONFIG_DIR", "config_names", "resolve_config", "resolve_config_args"]

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"


def config_names() -> list[str]:
    """Names of the shipped configs: `tiny`, `vggt`, ..., and the sweeps as `sweeps/layers`, ..."""
    return sorted(p.relative_to(CONFIG_DIR).with_suffix("").as_posix() for p in CONFIG_DIR.rglob("*.yaml"))


def resolve_config(value: str | Path) -> Path:
    """An existing file as it is; otherwise the shipped config of that name (`vggt`, `vggt.yaml`, `sweeps/loss`)."""
    path = Path(value)
    if path.is_file():
        return path
    shipped = CONFIG_DIR / path.with_suffix(".yaml")
    if path.suffix in ("", ".yaml") and not path.is_absolute() and shipped.is_file():
        return shipped
    raise FileNotFoundError(f"config {value} is neither a file nor a shipped config; pass a path to a YAML file "
                            f"or one of: {', '.join(config_names())}")


def _resolve_value(value: str) -> str:
    """A `--config` value resolved; inline YAML (jsonargparse takes it too) left as it is."""
    return value if ":" in value or "\n" in value else str(resolve_config(value))


def resolve_config_args(args: list[str]) -> list[str]:
    """`args` with every `--config NAME` / `--config=NAME` of a shipped config replaced by its path."""
    out = list(args)
    for i, arg in enumerate(out):
        if arg == "--config" and i + 1 < len(out):
            out[i + 1] = _resolve_value(out[i + 1])
        elif arg.startswith("--config="):
            out[i] = "--config=" + _resolve_value(arg.removeprefix("--config="))
    return out
