"""Time is an input: no code outside the ROS layer calls a clock.

Cores take ``now`` as an argument; a compute budget (the form optimizer's, a QP's solve time) or
an I/O runner takes an injected clock callable (its default may name ``time.perf_counter`` or
``time.monotonic``, which is a reference, not a call). The ROS layer (``nodes``) and the
benchmarks may read clocks: nodes use the node clock so ``use_sim_time`` drives them.
"""

from __future__ import annotations

import ast
import functools
from pathlib import Path

PKG = Path(__file__).resolve().parent.parent / "halo_ros"
CLOCK_CALLS = {("time", n) for n in ("monotonic", "monotonic_ns", "time", "time_ns",
                                      "perf_counter", "perf_counter_ns", "process_time")}
CLOCK_CALLS |= {("datetime", n) for n in ("now", "utcnow", "today")}
RUNTIME_FOLDERS = {"nodes", "benchmarks"}

#: Call sites still allowed, "path:function" -> why. Keep this short and justified.
ALLOWED: dict[str, str] = {
}


@functools.cache  # both tests walk every file
def _calls(path: Path) -> list[tuple[str, int, str]]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    found: list[tuple[str, int, str]] = []

    def visit(node: ast.AST, func: str) -> None:
        for child in ast.iter_child_nodes(node):
            name = func
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                name = child.name
            if isinstance(child, ast.Call) and isinstance(child.func, ast.Attribute):
                base = child.func.value
                base_name = base.attr if isinstance(base, ast.Attribute) else getattr(
                    base, "id", "")
                if (base_name, child.func.attr) in CLOCK_CALLS:
                    found.append((name, child.lineno, f"{base_name}.{child.func.attr}()"))
            visit(child, name)

    visit(tree, "<module>")
    return found


def test_no_clock_calls_outside_the_ros_layer():
    bad = []
    for path in sorted(PKG.rglob("*.py")):
        rel = path.relative_to(PKG)
        if rel.parts[0] in RUNTIME_FOLDERS:
            continue
        for func, line, call in _calls(path):
            if f"{rel.as_posix()}:{func}" not in ALLOWED:
                bad.append(f"halo_ros/{rel.as_posix()}:{line} in {func}: {call}")
    assert bad == [], "clock reads in a core:\n" + "\n".join(bad)


def test_the_allowlist_has_no_dead_entries():
    seen = set()
    for path in sorted(PKG.rglob("*.py")):
        rel = path.relative_to(PKG)
        seen |= {f"{rel.as_posix()}:{func}" for func, _, _ in _calls(path)}
    assert set(ALLOWED) <= seen, set(ALLOWED) - seen
