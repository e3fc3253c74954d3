"""Comments, docstrings and docs say what is true, not how it came to be: git holds history.

Scanned: every comment and docstring of ``halo_ros/``, ``test/`` and ``firmware/`` (Python),
and every line of ``README.md`` and ``docs/*.md``. Flagged: the clearest history phrases
(:data:`PHRASES`). "used to" after a form of "be" ("is used to sign") is usage, not history.
"""

from __future__ import annotations

import ast
import io
import re
import tokenize
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

#: Phrases that narrate a change (case-insensitive, whole words).
PHRASES = ("used to", "previously", "first version", "no longer", "any more", "anymore",
           "was changed", "now uses")
_PATTERN = re.compile(r"\b(" + "|".join(re.escape(p) for p in PHRASES) + r")\b", re.IGNORECASE)
#: "is used to ...": the passive of "use", not history.
_USAGE = re.compile(r"\b(is|are|be|been|being|was|were|get|gets)\s+used to\b", re.IGNORECASE)


def _hits(text: str) -> list[str]:
    """The history phrases in one line of prose."""
    found = []
    for m in _PATTERN.finditer(text):
        if m.group(1).lower() == "used to" and _USAGE.search(text[:m.end()]):
            continue
        found.append(m.group(1))
    return found


def python_prose(source: str) -> list[tuple[int, str]]:
    """(line, text) of every comment and docstring line of a Python source."""
    out = [(tok.start[0], tok.string)
           for tok in tokenize.generate_tokens(io.StringIO(source).readline)
           if tok.type == tokenize.COMMENT]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            doc = ast.get_docstring(node, clean=False)
            if doc:
                first = node.body[0].lineno
                out += [(first + i, line) for i, line in enumerate(doc.splitlines())]
    return sorted(out)


def findings(path: Path, text: str) -> list[str]:
    """``path:line: phrase`` for every history phrase in ``text`` (Python prose or markdown)."""
    if not _PATTERN.search(text):  # no phrase anywhere in the file: none in its prose
        return []
    lines = python_prose(text) if path.suffix == ".py" else enumerate(text.splitlines(), 1)
    return [f"{path}:{n}: {p!r}" for n, line in lines for p in _hits(line)]


def scanned_files() -> list[Path]:
    """The files the guard covers (this test excluded: it names the phrases)."""
    files = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    for folder in ("halo_ros", "test", "firmware"):
        files += sorted((ROOT / folder).rglob("*.py"))
    return [f for f in files if f.resolve() != Path(__file__).resolve()]


def test_no_history_phrases_in_comments_docstrings_and_docs():
    files = scanned_files()
    assert len(files) > 100 and any(f.suffix == ".md" for f in files)
    bad = [hit for f in files for hit in findings(f.relative_to(ROOT), f.read_text())]
    assert not bad, "history in prose (say what is true):\n" + "\n".join(bad)


def test_the_guard_catches_planted_history():
    planted = ('"""The planner previously held the form."""\n'
               "x = 1  # the first version used to clamp\n"
               'def f():\n    """No longer blocks; now uses a queue."""\n'
               'msg = "used to"  # a string, not prose: not flagged\n')
    assert findings(Path("a.py"), planted) == [
        "a.py:1: 'previously'", "a.py:2: 'first version'", "a.py:2: 'used to'",
        "a.py:4: 'No longer'", "a.py:4: 'now uses'"]
    assert findings(Path("a.md"), "It was changed to 2 Hz.\nThe key is used to sign.\n") == [
        "a.md:1: 'was changed'"]
