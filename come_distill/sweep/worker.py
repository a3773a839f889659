"""One sweep run: `come-train fit`, then `come-train test` with its best checkpoint, then result.json.

Usage: ``python -m come_distill.sweep.worker RUN_DIR COME_TRAIN_ARGS...`` (the arguments without a subcommand).
result.json is written last, atomically: its presence marks the run finished.
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Any

from come_distill.training.fit import fit_then_test

__all__ = ["FINGERPRINT_ENV", "RESULT", "main", "read_result", "train_and_test"]

RESULT = "result.json"
FINGERPRINT_ENV = "COME_SWEEP_FINGERPRINT"
"""Where the runner passes the run's config fingerprint, which result.json records."""


def read_result(run_dir: Path) -> dict[str, Any] | None:
    """A finished run's result.json, or None when the run has not finished."""
    path = run_dir / RESULT
    return json.loads(path.read_text()) if path.is_file() else None


def train_and_test(run_dir: Path, args: list[str]) -> dict[str, Any]:
    """`fit_then_test(args)`, written to result.json with the args and the run's fingerprint."""
    result = {"args": args, "fingerprint": os.environ.get(FINGERPRINT_ENV), **asdict(fit_then_test(args))}
    tmp = run_dir / (RESULT + ".tmp")
    tmp.write_text(json.dumps(result, indent=1))
    os.replace(tmp, run_dir / RESULT)
    return result


def main(argv: list[str] | None = None) -> int:
    """Entry point of the worker process."""
    run_dir, *args = sys.argv[1:] if argv is None else argv
    del sys.argv[1:]  # LightningCLI warns when it is given args while sys.argv has some
    train_and_test(Path(run_dir), args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
