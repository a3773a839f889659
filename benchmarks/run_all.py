"""Run every benchmark and print one table: figure, measured ratio, target, pass/miss, and the machine.

    python benchmarks/run_all.py --quick                               # small sizes, a few minutes on a CPU
    python benchmarks/run_all.py --device cuda --markdown README.md docs/benchmarks.md   # GPU server sizes

`--markdown FILE...` also writes the table (with the machine and the command) between the
`<!-- results -->` and `<!-- /results -->` lines of each FILE.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import bench_cache_overhead
import bench_loss_scaling
import bench_merging
import bench_online
import bench_predictor_flops
import bench_storage
import bench_teacher_path
import bench_train_input
from common import Result, arguments, cpu_times, machine, results_table, setup

BENCHMARKS = {
    "cache_overhead": bench_cache_overhead,
    "teacher_path": bench_teacher_path,
    "train_input": bench_train_input,
    "predictor_flops": bench_predictor_flops,
    "storage": bench_storage,
    "loss_scaling": bench_loss_scaling,
    "merging": bench_merging,
    "online": bench_online,
}
BEGIN, END = "<!-- results -->", "<!-- /results -->"


def write_markdown(path: Path, table: str, command: str, begin: str = BEGIN, end: str = END) -> None:
    """Replace the results block (`begin` ... `end`) of `path` with `table`."""
    text = path.read_text()
    if begin not in text or end not in text:
        raise SystemExit(f"{path} has no {begin} ... {end} block to write the results into")
    head, rest = text.split(begin, 1)
    tail = rest.split(end, 1)[1]
    path.write_text(f"{head}{begin}\n`{command}`\n\n{table}\n{end}{tail}")


def main(argv: list[str]) -> None:
    parser = arguments(__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="+", choices=list(BENCHMARKS), default=list(BENCHMARKS), help="these only")
    parser.add_argument("--markdown", type=Path, nargs="+", default=[], metavar="FILE",
                        help="write the table into these files' results blocks (README.md, docs/benchmarks.md)")
    args = parser.parse_args(argv)
    device = setup(args)
    started = cpu_times()
    results: list[Result] = []
    for name in args.only:
        start = time.perf_counter()
        rows = BENCHMARKS[name].run(args.quick, device)
        for row in rows:
            print(f"{'pass' if row.passed else 'MISS'}  {row.figure}: {row.measured} (target {row.target})", flush=True)
        print(f"      {name} took {time.perf_counter() - start:.0f} s", flush=True)
        results += rows
    table = results_table(results, machine(device, since=started))
    print(f"\n{table}")
    for path in args.markdown:
        write_markdown(path, table, " ".join(["python benchmarks/run_all.py", *argv]))


if __name__ == "__main__":
    main(sys.argv[1:])
