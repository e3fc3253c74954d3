"""The README is the front door: it links every page of docs/; no link in the README or in
docs/*.md points to a file that does not exist (relative to the page) or to an ``#anchor`` that
is no heading of its page; and every ``--option`` a page shows after an executable (or after
``python -m halo_ros...``) is one its parser defines."""

from __future__ import annotations

import ast
import functools
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
#: ``[text](target)`` of markdown, images included; the target up to a space or ``)``.
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
EXTERNAL = ("http://", "https://", "mailto:")


def local_links(page: Path, text: str) -> list[tuple[str, Path]]:
    """(as written, resolved path) of every relative link of a markdown page, code spans and
    fenced blocks left out."""
    text = re.sub(r"```.*?```", "", text, flags=re.DOTALL)
    text = re.sub(r"`[^`\n]*`", "", text)
    out = []
    for target in LINK.findall(text):
        if target.startswith(EXTERNAL) or target.startswith("#"):
            continue
        out.append((target, (page.parent / target.split("#", 1)[0]).resolve()))
    return out


def broken_links(pages: list[Path], root: Path = ROOT) -> list[str]:
    """``page: target`` (page relative to ``root``) of every relative link that names no
    existing file."""
    return [f"{page.relative_to(root)}: {target}" for page in pages
            for target, path in local_links(page, page.read_text()) if not path.exists()]


def pages() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def test_every_doc_page_is_linked_from_the_readme():
    docs = sorted((ROOT / "docs").glob("*.md"))
    assert len(docs) >= 10
    linked = {path for _, path in local_links(ROOT / "README.md", (ROOT / "README.md").read_text())}
    missing = [d.name for d in docs if d.resolve() not in linked]
    assert not missing, f"docs/ pages the README does not link: {missing}"


def test_no_link_points_to_a_missing_file():
    assert broken_links(pages()) == []


def test_a_planted_broken_link_is_found(tmp_path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "a.md").write_text("# A\n")
    readme = tmp_path / "README.md"
    readme.write_text("[a](docs/a.md#top) [b](docs/b.md) [web](https://example.com) "
                      "`[code](docs/c.md)`\n")
    assert broken_links([readme], tmp_path) == ["README.md: docs/b.md"]


# --- anchors: a `page.md#anchor` link names a heading of that page --------------------------

def slug(heading: str) -> str:
    """GitHub's anchor of a markdown heading: lower case, markup and punctuation dropped,
    spaces to hyphens."""
    text = re.sub(r"[`*]", "", heading).strip().lower()
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def anchors(text: str) -> set[str]:
    """The anchors of a markdown page's headings (fenced blocks left out); a repeated heading
    gets ``-1``, ``-2``, ... as on GitHub."""
    text = re.sub(r"```.*?```", "", text, flags=re.DOTALL)
    seen: dict[str, int] = {}
    out = set()
    for heading in re.findall(r"^#{1,6}\s+(.*?)\s*#*\s*$", text, flags=re.MULTILINE):
        s = slug(heading)
        n = seen.get(s, 0)
        seen[s] = n + 1
        out.add(s if n == 0 else f"{s}-{n}")
    return out


def broken_anchors(pages: list[Path], root: Path = ROOT) -> list[str]:
    """``page: target`` of every relative link whose ``#anchor`` names no heading of the
    markdown page it points to (the page itself for ``#anchor`` alone)."""
    out = []
    for page in pages:
        text = page.read_text()
        bare = re.sub(r"`[^`\n]*`", "", re.sub(r"```.*?```", "", text, flags=re.DOTALL))
        for target in LINK.findall(bare):
            if target.startswith(EXTERNAL) or "#" not in target:
                continue
            file, anchor = target.split("#", 1)
            dest = (page.parent / file).resolve() if file else page
            if dest.suffix == ".md" and dest.is_file() and anchor not in anchors(dest.read_text()):
                out.append(f"{page.relative_to(root)}: {target}")
    return out


def test_every_anchor_names_a_heading():
    assert broken_anchors(pages()) == []


def test_a_planted_broken_anchor_is_found(tmp_path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "a.md").write_text(
        "# A\n\n## The `bag_player` (replay)\n\n```\n# not a heading\n```\n## Twice\n## Twice\n")
    readme = tmp_path / "README.md"
    readme.write_text("[ok](docs/a.md#the-bag_player-replay) [ok](docs/a.md#twice-1) "
                      "[bad](docs/a.md#not-a-heading) [bad](docs/a.md#replay) [self](#a)\n")
    assert broken_anchors([readme], tmp_path) == [
        "README.md: docs/a.md#not-a-heading", "README.md: docs/a.md#replay", "README.md: #a"]


# --- options: every `--option` the docs show after an executable is one of its parser's -----

#: Modules whose parser an executable also uses besides its entry module's (subcommands).
EXTRA_PARSERS = {"halo_hw": ["halo_ros.tools.halo_hw"],
                 "halo_campaign": ["halo_ros.tools.campaign_report"]}
#: Options every executable takes (argparse's own, rclpy's).
COMMON_OPTIONS = {"--help", "--ros-args"}


def _module_file(module: str) -> Path:
    return ROOT / (module.replace(".", "/") + ".py")


@functools.cache
def parser_options(path: Path) -> frozenset[str]:
    """The ``--long`` option strings of every ``add_argument`` call in a Python source."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Call) and getattr(node.func, "attr", "") == "add_argument":
            out |= {a.value for a in node.args if isinstance(a, ast.Constant)
                    and isinstance(a.value, str) and a.value.startswith("--")}
    return frozenset(out)


def executable_sources() -> dict[str, list[Path]]:
    """Executable name (setup.py's nodes and tools) -> the sources of its parser."""
    from test_install import _setup_dict

    entries = {name: v[0] if isinstance(v, tuple) else v
               for name, v in {**_setup_dict("EXECUTABLES"), **_setup_dict("TOOLS")}.items()}
    return {name: [_module_file(entry.split(":")[0]),
                   *map(_module_file, EXTRA_PARSERS.get(name, []))]
            for name, entry in entries.items()}


def command_lines(text: str) -> list[str]:
    """Every line of a fenced block and every inline code span of a markdown page, each split
    at ``&&``, ``;`` and ``|``."""
    blocks = re.findall(r"```[^\n]*\n(.*?)```", text, flags=re.DOTALL)
    rest = re.sub(r"```.*?```", "", text, flags=re.DOTALL)
    lines = [ln for b in blocks for ln in b.splitlines()] + re.findall(r"`([^`\n]+)`", rest)
    return [part for ln in lines for part in re.split(r"&&|;|\|", ln.split(" #", 1)[0])]


def shown_options(line: str, exes: dict[str, list[Path]]) -> tuple[str, Path | None, set[str]]:
    """(program, its parser source or None, the ``--options`` shown) of one command: an
    executable (as a path, or after ``ros2 run halo_ros``), ``python -m halo_ros...`` or
    ``python FILE.py``; options up to ``--ros-args``."""
    words = line.replace("[", " ").replace("]", " ").split()
    if words[:3] == ["ros2", "run", "halo_ros"]:
        words = words[3:]
    if not words:
        return "", None, set()
    prog, args, source = words[0].rsplit("/", 1)[-1], words[1:], None
    if prog in exes:
        source = exes[prog]
    elif prog.startswith("python") and args[:1] == ["-m"] and len(args) > 1:
        prog, args, source = args[1], args[2:], [_module_file(args[1])]
    elif prog.startswith("python") and args and args[0].endswith(".py"):
        prog, args, source = args[0], args[1:], [ROOT / args[0]]
    if source is None or not all(s.is_file() for s in source):
        return prog, None, set()
    shown = set()
    for w in args:
        if w == "--ros-args":
            break
        if w.startswith("--"):
            shown.add(w.split("=", 1)[0].rstrip(".,:)"))
    return prog, source, shown


def unknown_options(pages: list[Path], exes: dict[str, list[Path]],
                    root: Path = ROOT) -> list[str]:
    """``page: program --option`` for every option a page shows that the program's parser
    does not define."""
    out = []
    for page in pages:
        for line in command_lines(page.read_text()):
            prog, sources, shown = shown_options(line.strip(), exes)
            if sources is None:
                continue
            known = COMMON_OPTIONS.union(*map(parser_options, sources))
            out += [f"{page.relative_to(root)}: {prog} {o}" for o in sorted(shown - known)]
    return out


def test_every_option_shown_for_an_executable_exists():
    exes = executable_sources()
    assert {"demo", "halo_hw", "bag_player", "halo_campaign"} <= set(exes)
    assert "--lockstep" in parser_options(exes["demo"][0])
    shown = [o for page in pages() for line in command_lines(page.read_text())
             for o in shown_options(line.strip(), exes)[2]]
    assert len(shown) >= 100  # the docs' commands are found, not skipped
    assert unknown_options(pages(), exes) == []


def test_a_planted_unknown_option_is_found(tmp_path):
    page = tmp_path / "a.md"
    page.write_text("```bash\n.venv/bin/demo --lockstep --seed 3 --fly-faster  # --not-this\n"
                    "ros2 run halo_ros bag_player B --loop --ros-args -p --x:=1\n```\n"
                    "Run `halo_hw move 3 0.9 [--speed 0.2] --sped 1` or "
                    "`python -m halo_ros.tools.robustness --shorter`; `pip install --user x`.\n")
    assert unknown_options([page], executable_sources(), tmp_path) == [
        "a.md: demo --fly-faster", "a.md: halo_hw --sped",
        "a.md: halo_ros.tools.robustness --shorter"]
