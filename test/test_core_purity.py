"""The core never imports rclpy: importing every core module leaves rclpy out of sys.modules."""

import pkgutil
import subprocess
import sys

import halo_ros

CORE_SKIP = {"halo_ros.nodes"}


def core_modules() -> list[str]:
    mods = []
    for m in pkgutil.walk_packages(halo_ros.__path__, "halo_ros."):
        if not any(m.name == s or m.name.startswith(s + ".") for s in CORE_SKIP):
            mods.append(m.name)
    return mods


def test_core_modules_do_not_import_rclpy():
    mods = core_modules()
    assert {"halo_ros.model", "halo_ros.allocation", "halo_ros.plant", "halo_ros.qp.core",
            "halo_ros.form_opt", "halo_ros.emulator"} <= set(mods)
    code = (
        "import importlib, sys\n"
        f"for m in {mods!r}:\n"
        "    importlib.import_module(m)\n"
        "bad = sorted(k for k in sys.modules if k == 'rclpy' or k.startswith('rclpy.'))\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True,
                         timeout=120)
    assert out.stdout.strip() == "", f"core imports rclpy: {out.stdout}"
