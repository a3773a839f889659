"""Sweep runs as worker subprocesses: resume, N at a time, a failure reported and survived."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from come_distill.sweep.grid import Run, SweepError
from come_distill.sweep.worker import FINGERPRINT_ENV, read_result

__all__ = ["LOG", "Outcome", "command", "execute", "plan"]

LOG = "log.txt"


@dataclass(frozen=True)
class Outcome:
    """What became of a run: `done` (ran now), `skipped` (finished before) or `failed`."""

    run: Run
    status: str
    result: dict[str, Any] | None
    log: Path
    message: str = ""


def command(run: Run) -> list[str]:
    """The worker command line of a run (fit, test, result.json)."""
    return [sys.executable, "-m", "come_distill.sweep.worker", str(run.dir), *run.args]


def _set_aside(run: Run, old: str, echo: Callable[[str], None]) -> None:
    """Keep a run that finished with another resolved config beside the one about to replace it."""
    kept = run.dir.with_name(f"{run.dir.name}.stale-{old[:12]}")
    if kept.exists():
        shutil.rmtree(kept)
    run.dir.rename(kept)
    echo(f"{run.name}: its config changed since it finished (an edited YAML?); running it again, the old run "
         f"is kept in {kept}")


def plan(runs: list[Run], echo: Callable[[str], None] = print) -> tuple[list[Run], list[Outcome]]:
    """Runs still to do, and those finished before with the same resolved config (fingerprint).

    A run finished with other arguments is refused; one finished with the same arguments but another
    resolved config (the YAML was edited) is set aside and run again. A result without a fingerprint
    (written before they were recorded) counts as finished when its arguments match.
    """
    todo, finished = [], []
    for run in runs:
        result = read_result(run.dir)
        if result is None:
            todo.append(run)
        elif result["args"] != run.args:
            raise SweepError(
                f"{run.dir} finished with other arguments ({' '.join(result['args'])}); "
                "use another --out, or delete that run to redo it"
            )
        elif result.get("fingerprint") not in (None, run.fingerprint):
            _set_aside(run, result["fingerprint"], echo)
            todo.append(run)
        else:
            finished.append(Outcome(run, "skipped", result, run.dir / LOG))
    return todo, finished


def _last_line(path: Path) -> str:
    """The last non-empty line of a log (where a traceback names its error)."""
    lines = [line for line in path.read_text(errors="replace").splitlines() if line.strip()]
    return lines[-1].strip() if lines else "(empty log)"


def _run_one(run: Run, env: dict[str, str]) -> Outcome:
    """Redo a run from a clean directory; its output goes to its log."""
    if run.dir.exists():
        shutil.rmtree(run.dir)  # an unfinished run's partial directory
    run.dir.mkdir(parents=True)
    log = run.dir / LOG
    env = {**env, FINGERPRINT_ENV: run.fingerprint}
    with log.open("w") as f:
        code = subprocess.run(command(run), check=False, stdout=f, stderr=subprocess.STDOUT, env=env).returncode
    result = read_result(run.dir)
    if code == 0 and result is not None:
        return Outcome(run, "done", result, log)
    return Outcome(run, "failed", None, log, f"exit code {code}: {_last_line(log)}")


def execute(todo: list[Run], jobs: int = 1, echo: Callable[[str], None] = print) -> list[Outcome]:
    """Run `todo`, `jobs` at a time; CPU threads are shared out among them unless OMP_NUM_THREADS is set."""
    env = dict(os.environ)
    env.setdefault("OMP_NUM_THREADS", str(max(1, len(os.sched_getaffinity(0)) // jobs)))  # the CPUs it may use
    outcomes = []
    start = time.perf_counter()
    with ThreadPoolExecutor(max(1, jobs)) as pool:
        futures = [pool.submit(_run_one, run, env) for run in todo]
        for i, future in enumerate(as_completed(futures), 1):
            outcome = future.result()
            outcomes.append(outcome)
            elapsed = f"{time.perf_counter() - start:.0f} s"
            if outcome.status == "done":
                echo(f"[{i}/{len(todo)}] done {outcome.run.name} ({elapsed})")
            else:
                echo(f"[{i}/{len(todo)}] FAILED {outcome.run.name}: {outcome.message}\n    log: {outcome.log}")
    return outcomes
