"""``halo_bench``: run the benchmarks (not part of the test suite) and print a Markdown table.

Input: none (each benchmark builds its own problem). Output: the table on stdout, progress on
stderr; ``--output FILE`` also writes the table (Markdown) to FILE; ``--record`` writes the rows
into the results file (JSON, default ``docs/benchmarks.json`` of the checkout), replacing only
the areas that ran, from which ``python -m halo_ros.tools.docgen`` makes ``docs/benchmarks.md``.
Exit codes: 0 done, 2 bad arguments.
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import pkgutil
import platform
import sys
import time
from dataclasses import asdict
from pathlib import Path

import halo_ros.benchmarks as pkg
from halo_ros.benchmarks.common import Row
from halo_ros.tools import bench_results

SKIP = ("common", "cli", "__main__")
#: Iterations of the speed probe's loop.
PROBE_LOOPS = 1_000_000
DEFAULT_RESULTS = Path(__file__).resolve().parents[2] / "docs" / "benchmarks.json"


def modules() -> list[str]:
    """Names of the benchmark modules (the areas)."""
    return sorted(m.name for m in pkgutil.iter_modules(pkg.__path__) if m.name not in SKIP)


def speed_probe(repeats: int = 5) -> float:
    """ms of a fixed pure-Python workload (float arithmetic in a loop), the best of
    ``repeats``: how fast this machine runs Python today."""
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        x = 0.0
        for i in range(PROBE_LOOPS):
            x = x * 0.5 + i
        best = min(best, time.perf_counter() - t0)
    return 1e3 * best


def as_dicts(rows: list[tuple[str, Row]]) -> list[dict]:
    return [{"area": area, **asdict(r)} for area, r in rows]


def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    ap = argparse.ArgumentParser(
        prog="halo_bench", description=__doc__.replace("``", ""),
        formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer samples (a few minutes in all)")
    ap.add_argument("--only", nargs="+", default=None, choices=modules(), metavar="AREA",
                    help="run only these areas: " + ", ".join(modules()))
    ap.add_argument("--output", metavar="FILE", help="also write the Markdown table to FILE")
    ap.add_argument("--record", nargs="?", const=str(DEFAULT_RESULTS), metavar="JSON",
                    help="write the rows into this results file (default: docs/benchmarks.json)")
    args = ap.parse_args(argv)
    probe = speed_probe()
    results: list[tuple[str, Row]] = []
    for name in args.only or modules():
        t0 = time.perf_counter()
        print(f"[bench] {name} ...", file=sys.stderr, flush=True)
        mod = importlib.import_module(f"halo_ros.benchmarks.{name}")
        for row in mod.run(args.quick):
            results.append((name, row))
        print(f"[bench] {name} done in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    machine = (f"{platform.machine()}, {os.cpu_count()} cores, Python "
               f"{platform.python_version()}, load {os.getloadavg()[0]:.1f}, "
               f"speed probe {probe:.0f} ms")
    data = {"runs": {}, "rows": as_dicts(results)}
    run = {"date": time.strftime("%Y-%m-%d"), "machine": machine,
           "command": " ".join(["halo_bench"] + (["--quick"] if args.quick else [])
                               + (["--only", *args.only] if args.only else []))}
    out = bench_results.markdown(bench_results.record(data, data["rows"], run))
    print(out)
    if args.output:
        Path(args.output).write_text(out, encoding="utf-8")
    if args.record:
        path = Path(args.record)
        bench_results.save(path, bench_results.record(bench_results.load(path),
                                                      data["rows"], run))
        print(f"[bench] recorded {len(results)} rows in {path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
