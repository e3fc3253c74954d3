"""``halo_bench``: run the benchmarks (not part of the test suite) and print a Markdown table.

Usage: ``halo_bench [--quick] [--only NAME ...] [--output FILE]``. NAME is a module of
:mod:`halo_ros.benchmarks` (model, allocation, planner, form, bridge, ...).
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import platform
import sys
import time

import halo_ros.benchmarks as pkg
from halo_ros.benchmarks.common import Row

SKIP = ("common", "cli", "__main__")


def modules() -> list[str]:
    """Names of the benchmark modules."""
    return sorted(m.name for m in pkgutil.iter_modules(pkg.__path__) if m.name not in SKIP)


def table(rows: list[tuple[str, Row]]) -> str:
    """Markdown table of results."""
    lines = ["| area | benchmark | median | p99 | unit | target | note |",
             "|---|---|---:|---:|---|---|---|"]
    for area, r in rows:
        lines.append(f"| {area} | {r.name} | {r.median:.4g} | {r.p99:.4g} | {r.unit} | "
                     f"{r.target} | {r.note} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer samples")
    ap.add_argument("--only", nargs="*", default=None, choices=modules())
    ap.add_argument("--output", help="also write the table to this file")
    args = ap.parse_args(argv)
    results: list[tuple[str, Row]] = []
    for name in args.only or modules():
        t0 = time.perf_counter()
        print(f"[bench] {name} ...", file=sys.stderr, flush=True)
        mod = importlib.import_module(f"halo_ros.benchmarks.{name}")
        for row in mod.run(args.quick):
            results.append((name, row))
        print(f"[bench] {name} done in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    header = f"Machine: {platform.processor() or platform.machine()}, Python " \
             f"{platform.python_version()}, {time.strftime('%Y-%m-%d')}\n\n"
    out = header + table(results)
    print(out)
    if args.output:
        with open(args.output, "w", encoding="utf-8") as f:
            f.write(out + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
