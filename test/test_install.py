"""Both install layouts put every executable where `ros2 run halo_ros <exe>` looks."""

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest
from test_doc_links import broken_links

ROOT = Path(__file__).resolve().parent.parent
LAUNCH_FILES = ["sim.launch.py", "robot.launch.py"]


def _setup_dict(name: str) -> dict[str, str]:
    """setup.py's dict ``name`` (EXECUTABLES, TOOLS), without running it."""
    for node in ast.parse((ROOT / "setup.py").read_text()).body:
        if isinstance(node, ast.Assign) and getattr(node.targets[0], "id", "") == name:
            return ast.literal_eval(node.value)
    raise AssertionError(f"setup.py has no {name}")


#: Every node and every tool: each reachable as `ros2 run halo_ros <name>`.
EXES = [*_setup_dict("EXECUTABLES"), *_setup_dict("TOOLS")]


def test_the_layout_check_covers_the_nodes_and_the_tools():
    assert {"flight_controller", "mocap_bridge", "demo", "halo_analyze", "halo_form",
            "halo_bag_recover", "halo_bench"} <= set(EXES)
#: What the config layer must find in each layout (the node schema entry points).
SCHEMAS_CODE = ("from importlib import metadata; "
                "from halo_ros.core.config import NODE_SCHEMAS as s; "
                "print(metadata.distribution('halo_ros').locate_file('')); print(sorted(s))")
#: Data files besides the launch files: (share/halo_ros/<path>, the checkout's file).
DATA = ["rviz/halo.rviz", "foxglove/halo_layout.json"]


def _copy_tree(dst: Path) -> Path:
    """Copy the package sources (not .venv/build) so builds do not touch the work tree."""
    src = dst / "src"
    subprocess.run(["git", "-C", str(ROOT), "ls-files", "-co", "--exclude-standard", "-z"],
                   check=True, capture_output=True)
    files = subprocess.run(["git", "-C", str(ROOT), "ls-files", "-co", "--exclude-standard"],
                           check=True, capture_output=True, text=True).stdout.split()
    for rel in files:
        target = src / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        if (ROOT / rel).is_file():
            target.write_bytes((ROOT / rel).read_bytes())
    return src


def _check_layout(prefix: Path, config: bool = True) -> None:
    for exe in EXES:
        path = prefix / "lib" / "halo_ros" / exe
        assert path.is_file(), f"missing {path}"
        assert os.access(path, os.X_OK), f"not executable: {path}"
    assert (prefix / "share/ament_index/resource_index/packages/halo_ros").is_file()
    assert (prefix / "share/halo_ros/package.xml").is_file()
    assert (prefix / "share/halo_ros/config/halo.yaml").is_file() == config
    assert (prefix / "share/halo_ros/config/campaigns/robustness.yaml").is_file() == config
    for name in LAUNCH_FILES:  # `ros2 launch halo_ros <name>` looks in share/halo_ros/launch
        path = prefix / "share/halo_ros/launch" / name
        assert path.is_file(), f"missing {path}"
        assert path.read_text() == (ROOT / "launch" / name).read_text()
    for rel in DATA:  # the live view's RViz config and Foxglove layout
        path = prefix / "share/halo_ros" / rel
        assert path.is_file(), f"missing {path}"
        assert path.read_bytes() == (ROOT / rel).read_bytes()
    docs = sorted((prefix / "share/halo_ros/docs").glob("*.md"))
    assert {p.name for p in docs} == {p.name for p in (ROOT / "docs").glob("*.md")}
    # the installed pages stand alone: every figure and page they link is installed with them
    assert broken_links(docs, prefix) == []


def _site_packages(prefix: Path) -> str:
    v = f"python{sys.version_info.major}.{sys.version_info.minor}"
    return os.pathsep.join(str(p) for p in (prefix / "lib" / v / "site-packages",
                                            prefix / "local" / "lib" / v / "site-packages"))


def _schemas_found(env: dict[str, str], cwd: Path, prefix: Path) -> None:
    """The layout's own entry points (not the running venv's) give the config layer every
    node's schema."""
    where, found = subprocess.run([sys.executable, "-c", SCHEMAS_CODE], env=env,
                                  capture_output=True, text=True, timeout=60, cwd=str(cwd),
                                  check=True).stdout.strip().splitlines()
    assert Path(where).resolve().is_relative_to(prefix.resolve()), where
    assert found == str(sorted(_setup_dict("EXECUTABLES")))


def _run(exe_path: Path, prefix: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=_site_packages(prefix))
    return subprocess.run([str(exe_path), "--help"], check=False, env=env, capture_output=True,
                          text=True, timeout=60, cwd=str(prefix))


@pytest.mark.timeout(300)
def test_colcon_style_install_puts_executables_in_lib(tmp_path):
    src = _copy_tree(tmp_path)
    prefix = tmp_path / "install"
    subprocess.run(
        [sys.executable, "setup.py", "-q", "install", "--prefix", str(prefix),
         "--single-version-externally-managed", "--record", str(tmp_path / "rec.txt")],
        cwd=src, check=True, capture_output=True)
    _check_layout(prefix)
    assert not (prefix / "bin" / "flight_controller").exists()
    # The installed script is a real console script running our code.
    r = _run(prefix / "lib" / "halo_ros" / "bag_player", prefix)
    assert "Traceback" not in r.stderr, r.stderr
    _schemas_found(dict(os.environ, PYTHONPATH=_site_packages(prefix)), prefix, prefix)


@pytest.mark.timeout(300)
def test_pip_install_has_bin_scripts_and_ros2_run_forwarders(tmp_path):
    src = _copy_tree(tmp_path)
    prefix = tmp_path / "venv_prefix"
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
         "--ignore-installed",  # else pip uninstalls the running venv's copy first
         "--prefix", str(prefix), str(src)],
        check=True, capture_output=True)
    _check_layout(prefix)
    for exe in EXES:
        assert (prefix / "bin" / exe).is_file(), exe
    via_bin = _run(prefix / "bin" / "bag_player", prefix)
    via_lib = _run(prefix / "lib" / "halo_ros" / "bag_player", prefix)
    assert "Traceback" not in via_lib.stderr, via_lib.stderr
    assert (via_lib.returncode, via_lib.stdout) == (via_bin.returncode, via_bin.stdout)
    _schemas_found(dict(os.environ, PYTHONPATH=_site_packages(prefix)), prefix, prefix)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_editable_install_has_the_same_ros2_run_layout(tmp_path):
    """``pip install -e .`` (a contributor's install) gives lib/halo_ros/<exe> like a wheel."""
    src = _copy_tree(tmp_path)
    prefix = tmp_path / "editable_prefix"
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
         "--ignore-installed", "--prefix", str(prefix), "-e", str(src)],
        check=True, capture_output=True)
    _check_layout(prefix, config=False)  # the config is read from the source tree
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(src), _site_packages(prefix)]))
    r = subprocess.run([str(prefix / "lib" / "halo_ros" / "bag_player"), "--help"], check=False,
                       env=env,
                       capture_output=True, text=True, timeout=60, cwd=str(tmp_path))
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    code = "import halo_ros.core.config as c; print(c.default_config_path())"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=60, cwd=str(tmp_path), check=True).stdout.strip()
    assert Path(out) == src / "config" / "halo.yaml"
    _schemas_found(env, tmp_path, prefix)


@pytest.mark.slow  # (about 16 s: pip's isolated build fetches setuptools and wheel)
@pytest.mark.timeout(300)
def test_a_venv_with_the_interpreters_own_pip_gets_bin_and_lib_executables(tmp_path):
    """docs/install.md's recipe: ``python3 -m venv`` (the pip that the interpreter bundles,
    23.0.1 on Debian 12's 3.11, with no ``wheel``) then ``pip install``: the executables are in
    the venv's ``bin/`` and ``lib/halo_ros/`` alike (a legacy ``setup.py install`` puts them in
    ``lib/halo_ros`` only). Builds in pip's isolated build environment, as a user's does."""
    src = _copy_tree(tmp_path)
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, capture_output=True)
    r = subprocess.run([str(venv / "bin" / "pip"), "install", "-q", "--no-deps", str(src)],
                       check=False, capture_output=True, text=True, timeout=280)
    assert r.returncode == 0, r.stderr[-2000:]
    for exe in EXES:
        assert (venv / "bin" / exe).is_file(), exe
        assert (venv / "lib" / "halo_ros" / exe).is_file(), exe


def test_the_build_backend_is_declared():
    """Every pip then builds a wheel (PEP 517), none runs ``setup.py install``."""
    import tomllib

    system = tomllib.loads((ROOT / "pyproject.toml").read_text())["build-system"]
    assert system["build-backend"] == "setuptools.build_meta"
    assert {r.split(">")[0].split("=")[0] for r in system["requires"]} == {"setuptools", "wheel"}
