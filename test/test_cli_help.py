"""Every command-line tool's ``--help`` names its inputs, outputs and exit codes, in plain
text (no reStructuredText backticks)."""

from __future__ import annotations

import importlib
import sys

import pytest

#: Tool -> its entry point (setup.py's console scripts).
TOOLS = {
    "halo_form": "halo_ros.tools.form_cli:main",
    "halo_analyze": "halo_ros.tools.analysis:main",
    "halo_bag_recover": "halo_ros.tools.bags:recover_main",
    "halo_bench": "halo_ros.benchmarks.cli:main",
    "halo_hw": "halo_ros.nodes.halo_hw:main",
    "halo_campaign": "halo_ros.tools.campaign:main",
    "demo": "halo_ros.nodes.demo:main",
    "bag_recorder": "halo_ros.nodes.bag_recorder:main",
    "bag_player": "halo_ros.nodes.bag_player:main",
}


def help_text(entry: str, monkeypatch, capsys) -> tuple[int, str, str]:
    """(exit code, stdout, stderr) of the entry point called with ``--help`` as a script
    would (``sys.argv``; 80 columns, as in a pipe), in this process: the modules are the ones
    the other tests import, an interpreter's start-up per tool would only add time."""
    module, func = entry.split(":")
    monkeypatch.setattr(sys, "argv", ["x", "--help"])
    monkeypatch.setenv("COLUMNS", "80")
    capsys.readouterr()
    try:
        code = getattr(importlib.import_module(module), func)()
    except SystemExit as e:
        code = e.code
    out, err = capsys.readouterr()
    return (0 if code is None else code), out, err


def problems(text: str) -> list[str]:
    out = []
    if "Exit codes" not in text:
        out.append("no 'Exit codes'")
    if "Input" not in text:
        out.append("no 'Input'")
    if "Output" not in text:
        out.append("no 'Output'")
    if "``" in text:
        out.append("RST backticks")
    return out


@pytest.mark.parametrize("tool", TOOLS)
def test_help_names_inputs_outputs_and_exit_codes(tool, monkeypatch, capsys):
    code, out, err = help_text(TOOLS[tool], monkeypatch, capsys)
    assert code == 0, err
    assert problems(out) == [], out
    assert "0" in out.split("Exit codes", 1)[1]


def test_the_check_fails_on_rst_and_on_a_missing_section():
    assert problems("Input: a bag. Output: ``x.png``. Exit codes: 0") == ["RST backticks"]
    assert problems("Input: a bag. Output: a table.") == ["no 'Exit codes'"]


def test_every_tool_of_setup_py_is_checked():
    from test_install import _setup_dict

    assert set(_setup_dict("TOOLS")) <= set(TOOLS)
    assert {k: v for k, v in _setup_dict("TOOLS").items()} == \
        {k: TOOLS[k] for k in _setup_dict("TOOLS")}
