"""The report of a campaign's ``results.parquet``: ``campaign_report.md`` and sensitivity PNGs.

- success rate with its Wilson 95 % interval (:func:`wilson`), overall and per figure;
- quantiles of every figure (in the demo's display units);
- the worst runs (failed first, then by how close their worst figure is to its limit), each with
  the ``demo --lockstep`` command that flies it again exactly;
- ``sensitivity_<figure>.png``: each figure against each sampled value (vector components one
  by one, constant ones left out), passed runs green, failed red, the limit dashed.

``halo_campaign report RESULTS [--out DIR]`` (RESULTS: a results.parquet or its folder).
"""

from __future__ import annotations

import argparse
import json
import math
import re
import shlex
import sys
from pathlib import Path
from typing import Any

import numpy as np

#: z of a two-sided 95 % interval.
Z95 = 1.959963984540054
QUANTILES = (0.0, 0.05, 0.25, 0.5, 0.75, 0.95, 1.0)
WORST = 10


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a proportion ``k`` / ``n`` (``(nan, nan)`` for n = 0)."""
    if n <= 0:
        return math.nan, math.nan
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


#: Columns of results.parquet the report reads (every campaign table has them).
REQUIRED_COLUMNS = ("run", "seed", "passed", "reason", "config")
#: Keys of each figure in the metadata.
FIGURE_KEYS = ("name", "limit", "unit", "scale", "at_least")


def read_results(path: str | Path) -> tuple[Any, dict[str, Any]]:
    """(DataFrame, campaign metadata) of a results.parquet (or the folder holding it).
    ValueError (one line naming the file) for a missing file, a file that is not parquet, a
    table without the campaign's columns, or metadata that is not the campaign's."""
    import pyarrow.parquet as pq

    p = Path(path)
    if p.is_dir():
        p = p / "results.parquet"
    if not p.is_file():
        raise ValueError(f"{p}: no such file (a campaign's results.parquet or its folder)")
    try:
        table = pq.read_table(p)
    except Exception as exc:  # noqa: BLE001 - pyarrow raises its own types for damaged files
        raise ValueError(f"{p}: not a readable parquet file ({type(exc).__name__}: "
                         f"{' '.join(str(exc).split())[:150]})") from None
    missing = [c for c in REQUIRED_COLUMNS if c not in table.column_names]
    if missing:
        raise ValueError(f"{p}: not a halo_campaign results table (no column "
                         f"{', '.join(missing)})")
    raw = (table.schema.metadata or {}).get(b"halo_campaign")
    meta = {"figures": [], "sampled": [], "spec": {}}
    if raw:
        try:
            meta = json.loads(raw)
            if not isinstance(meta, dict) or not all(
                    isinstance(f, dict) and all(k in f for k in FIGURE_KEYS)
                    for f in meta.get("figures") or []):
                raise ValueError("not a mapping with figures of name, limit, unit, scale, "
                                 "at_least")
        except ValueError as exc:
            raise ValueError(f"{p}: bad halo_campaign metadata ({exc})") from None
    return table.to_pandas(), meta


def slug(name: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", name.lower()).strip("_")


def badness(df: Any, figures: list[dict[str, Any]]) -> np.ndarray:
    """Per run: the largest value / limit over the error figures (``value <= limit``; the
    at-least ones, completion and duration, are pass/fail); inf for a missing value."""
    worst = np.zeros(len(df))
    for f in figures:
        if f["at_least"]:
            continue
        v = df[f["name"]].to_numpy(dtype=float) if f["name"] in df else np.full(len(df), np.nan)
        lim = float(f["limit"])
        with np.errstate(divide="ignore", invalid="ignore"):
            r = v / lim if lim > 0 else np.where(v > lim, np.inf, 0.0)
        r = np.where(np.isfinite(r), r, np.inf)
        worst = np.maximum(worst, r)
    return worst


def reproduce_command(out: Path, run: dict[str, Any]) -> str:
    """The command that flies ``run`` again exactly and prints its figures."""
    cfg = out / str(run["config"])
    return (f"demo --lockstep --config {shlex.quote(str(cfg))} --seed {int(run['seed'])} "
            f"--keep-going --no-plots -o {shlex.quote(str(out / 'replay' / Path(cfg).stem))}")


def _cell(text: str) -> str:
    """``text`` for a markdown table cell (a figure name may hold ``|``)."""
    return str(text).replace("|", "\\|")


def _fmt(v: float, scale: float = 1.0, prec: int = 2) -> str:
    return "n/a" if not math.isfinite(v) else f"{v * scale:.{prec}f}"


def _pct(k: int, n: int) -> str:
    lo, hi = wilson(k, n)
    if not n:
        return "- | -"
    return f"{100.0 * k / n:.1f} % ({k}/{n}) | {100 * lo:.1f} – {100 * hi:.1f} %"


def sensitivity_plots(df: Any, meta: dict[str, Any], out: Path) -> list[Path]:
    """One PNG per figure: the figure against every sampled column, pass/fail coloured."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = [c for c in meta.get("sampled", [])  # a constant component says nothing
            if c in df and _numeric(df[c]) and df[c].nunique() > 1]
    written = []
    if not cols or df.empty:
        return written
    passed = df["passed"].to_numpy(dtype=bool)
    ncol = min(4, len(cols))
    nrow = math.ceil(len(cols) / ncol)
    for f in meta.get("figures", []):
        if f["name"] not in df:
            continue
        y = df[f["name"]].to_numpy(dtype=float) * float(f["scale"])
        fig, axes = plt.subplots(nrow, ncol, figsize=(3.2 * ncol, 2.6 * nrow), squeeze=False)
        for ax, c in zip(axes.flat, cols, strict=False):
            x = df[c].to_numpy(dtype=float)
            ax.scatter(x[passed], y[passed], s=10, c="tab:green", label="passed")
            ax.scatter(x[~passed], y[~passed], s=10, c="tab:red", label="failed")
            ax.axhline(float(f["limit"]) * float(f["scale"]), color="k", ls="--", lw=0.8)
            ax.set_xlabel(c, fontsize=7)
            ax.tick_params(labelsize=6)
            ax.grid(True, lw=0.3)
        for ax in list(axes.flat)[len(cols):]:
            ax.set_visible(False)
        axes[0][0].set_ylabel(f"{f['name']} [{f['unit']}]" if f["unit"] else f["name"],
                              fontsize=7)
        axes[0][0].legend(fontsize=6)
        fig.suptitle(f"{f['name']} against the sampled parameters", fontsize=9)
        fig.tight_layout()
        path = out / f"sensitivity_{slug(f['name'])}.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        written.append(path)
    return written


def _numeric(series: Any) -> bool:
    return series.dtype.kind in "biuf"


def report_text(df: Any, meta: dict[str, Any], out: Path, pngs: list[Path]) -> str:
    """The campaign_report.md text."""
    n = len(df)
    k = int(df["passed"].sum()) if n else 0
    figures = meta.get("figures", [])
    spec = meta.get("spec", {})
    lines = ["# Campaign report", "",
             (f"{n} of {meta.get('runs', n)} runs finished; master seed "
              f"{meta.get('seed', spec.get('seed', '?'))}; "
             f"base config `{meta.get('base_config', '?')}`."), "",
             "Sampled: " + (", ".join(f"`{key}` {json.dumps(v)}" for key, v in
                                      (spec.get("sample") or {}).items()) or "nothing") + ".",
             ""]
    if spec.get("set"):
        lines += ["Set: " + ", ".join(f"`{key}` = {json.dumps(v)}"
                                      for key, v in spec["set"].items()) + ".", ""]
    lines += ["## Success rate (Wilson 95 % interval)", "",
              "| | passed | 95 % interval |", "|---|---|---|", f"| every figure | {_pct(k, n)} |"]
    for f in figures:
        col = f"{f['name']} passed"
        kf = int(df[col].fillna(False).astype(bool).sum()) if col in df else 0
        lines.append(f"| {_cell(f['name'])} | {_pct(kf, n)} |")
    if "completed" in df:
        lines.append(f"| mission flown to its end | {_pct(int(df['completed'].sum()), n)} |")
    lines += ["", "## Figures (quantiles over the runs)", "",
              "| figure | limit | " + " | ".join(
                  "min" if q == 0 else "max" if q == 1 else f"{100 * q:g} %" for q in QUANTILES)
              + " |", "|---" * (len(QUANTILES) + 2) + "|"]
    for f in figures:
        v = df[f["name"]].to_numpy(dtype=float) if f["name"] in df else np.zeros(0)
        v = v[np.isfinite(v)]
        qs = np.quantile(v, QUANTILES) if v.size else [math.nan] * len(QUANTILES)
        op = ">=" if f["at_least"] else "<="
        unit = f" {f['unit']}" if f["unit"] else ""
        lines.append(f"| {_cell(f['name'])}{f' [{unit.strip()}]' if unit else ''} | {op} "
                     f"{_fmt(f['limit'], f['scale'])} | "
                     + " | ".join(_fmt(q, f["scale"]) for q in qs) + " |")
    if "cpu_time" in df and n:
        lines += ["", (f"CPU per run: median {df['cpu_time'].median():.1f} s, total "
                      f"{df['cpu_time'].sum():.0f} s; simulated per run: median "
                      f"{df['sim_time'].median():.1f} s.")]
    bad = badness(df, figures)
    order = sorted(range(n), key=lambda i: (bool(df["passed"].iloc[i]), -bad[i],
                                             int(df["run"].iloc[i])))[:WORST]
    lines += ["", f"## The {min(WORST, n)} worst runs", "",
              ("Failed runs first, then by their worst figure's share of its limit. Each command "
              "flies the run again exactly (its config file and seed) and prints its figures."),
              ""]
    for i in order:
        r = df.iloc[i].to_dict()
        share = "inf" if not math.isfinite(bad[i]) else f"{100 * bad[i]:.0f} %"
        verdict = "PASS" if r["passed"] else f"FAIL ({r['reason']})"
        lines += [(f"- run {int(r['run'])}, seed {int(r['seed'])}: {verdict}; worst figure at "
                  f"{share} of its limit"),
                  "", "  ```sh", f"  {reproduce_command(out, r)}", "  ```", ""]
    if pngs:
        lines += ["## Sensitivity", "",
                  ("Each figure against each sampled value (passed green, failed red, the limit "
                  "dashed):"), ""]
        lines += [f"- [{p.name}]({p.name})" for p in pngs]
    return "\n".join(lines).rstrip() + "\n"


def write_report(results: str | Path, out: str | Path | None = None,
                 plots: bool = True) -> Path:
    """Write ``campaign_report.md`` (and the PNGs) of ``results`` into ``out`` (default: the
    results' folder); its path."""
    df, meta = read_results(results)
    res = Path(results)
    folder = Path(out) if out is not None else (res if res.is_dir() else res.parent)
    folder.mkdir(parents=True, exist_ok=True)
    pngs = sensitivity_plots(df, meta, folder) if plots else []
    runs_root = res if res.is_dir() else res.parent
    path = folder / "campaign_report.md"
    path.write_text(report_text(df, meta, runs_root, pngs), encoding="utf-8")
    return path


def main(argv: list[str] | None = None) -> int:
    """``halo_campaign report RESULTS [--out DIR] [--no-plots]``."""
    ap = argparse.ArgumentParser(prog="halo_campaign report",
                                 description="campaign_report.md + PNGs of a results.parquet")
    ap.add_argument("results", help="results.parquet or the campaign's output folder")
    ap.add_argument("--out", default=None, help="report folder (default: the results' folder)")
    ap.add_argument("--no-plots", action="store_true", help="no sensitivity PNGs")
    args = ap.parse_args(argv)
    try:
        path = write_report(args.results, args.out, not args.no_plots)
    except (OSError, ValueError) as exc:
        print(f"halo_campaign report: error: {exc}", file=sys.stderr)
        return 1
    print(path)
    return 0
