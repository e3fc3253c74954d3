"""Benchmark results as data: ``docs/benchmarks.json`` is the source, ``docs/benchmarks.md`` its
generated table.

``halo_bench --record`` replaces the rows of the areas it ran (and their run notes: date,
machine, command) and leaves the other areas as they were, so a partial rerun keeps the table
whole and says, per area, when and how each row was measured.

File layout (JSON)::

    {"runs": {"<area>": {"date": "YYYY-MM-DD", "command": "...", "machine": "..."}},
     "rows": [{"area": "...", "name": "...", "median": 1.0, "p99": 2.0, "unit": "µs",
               "target": "", "note": ""}, ...]}
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

ROW_KEYS = ("area", "name", "median", "p99", "unit", "target", "note")

INTRO = """# Benchmarks

`halo_bench` (also `ros2 run halo_ros halo_bench`) runs the modules of `halo_ros/benchmarks/`
and prints a Markdown table; it is not part of the test suite. `halo_bench --quick` takes fewer
samples; `--only AREA ...` runs some areas; `--record` writes the rows into
`docs/benchmarks.json`, the source of the table below, replacing only the areas that ran.
`python -m halo_ros.tools.docgen` regenerates this page from it (a test keeps them equal).

The form rows compare with a scipy SLSQP reference on the same problem. The robustness rows run
in simulated time: the figure is the worst of the scenario's errors as a fraction of its limit,
and the note gives the errors.

The machine column gives the load average and, where measured, the speed probe: the ms of a
fixed pure-Python loop (the best of five) at the start of the run. A shared virtual machine's
speed moves by tens of per cent from one day to the next; rows of different dates compare in
the ratio of their probes.
"""


def load(path: Path) -> dict[str, Any]:
    """The results file, or an empty one when it does not exist."""
    if not path.exists():
        return {"runs": {}, "rows": []}
    data = json.loads(path.read_text(encoding="utf-8"))
    for row in data["rows"]:
        missing = [k for k in ROW_KEYS if k not in row]
        if missing:
            raise ValueError(f"{path}: row {row.get('name')!r} lacks {', '.join(missing)}")
    return data


def record(data: Mapping[str, Any], rows: Iterable[Mapping[str, Any]],
           run: Mapping[str, str]) -> dict[str, Any]:
    """``data`` with the areas of ``rows`` replaced by ``rows``, each area's run note ``run``."""
    rows = [{k: r[k] for k in ROW_KEYS} for r in rows]
    areas = {r["area"] for r in rows}
    kept = [r for r in data["rows"] if r["area"] not in areas]
    runs = {a: v for a, v in data["runs"].items() if a not in areas}
    runs.update({a: dict(run) for a in areas})
    ordered = sorted(kept + rows, key=lambda r: r["area"])  # stable: order within an area kept
    return {"runs": dict(sorted(runs.items())), "rows": ordered}


def save(path: Path, data: Mapping[str, Any]) -> None:
    path.write_text(json.dumps(data, indent=1, ensure_ascii=False) + "\n", encoding="utf-8")


def _num(v: float) -> str:
    return f"{v:.4g}"


def _cell(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def markdown(data: Mapping[str, Any]) -> str:
    """The benchmark page: intro, when each area was measured, and one row per result."""
    lines = [INTRO, "## When each area was measured", "",
             "| area | date | machine | command |", "|---|---|---|---|"]
    for area, run in data["runs"].items():
        lines.append(f"| {area} | {run.get('date', '')} | {_cell(run.get('machine', ''))} | "
                     f"`{run.get('command', '')}` |")
    lines += ["", "## Results", "",
              "| area | benchmark | median | p99 | unit | target | note |",
              "|---|---|---:|---:|---|---|---|"]
    for r in data["rows"]:
        lines.append(f"| {r['area']} | {_cell(r['name'])} | {_num(r['median'])} | "
                     f"{_num(r['p99'])} | {r['unit']} | {_cell(r['target'])} | "
                     f"{_cell(r['note'])} |")
    return "\n".join(lines) + "\n"
