"""One source per parameter: every node's halo.yaml section matches its core's schema.

Each executable's node module names its schema dataclass as ``PARAMS`` (fields made with
:func:`halo_ros.core.params.param`). The shipped halo.yaml may only hold keys of that schema,
each valid; the schema's defaults are what a node runs with when the file omits a key.
"""

from __future__ import annotations

import importlib
import math
from dataclasses import dataclass

import pytest
import yaml

from halo_ros.core.config import ConfigError
from halo_ros.core.params import as_values, build, param, specs

EXECUTABLES = ("flight_controller", "transformation_planner", "form_optimizer",
               "hardware_bridge", "simulator", "bag_recorder", "bag_player", "mission")


def _schema(exe: str) -> type:
    pytest.importorskip("rclpy")
    mod = importlib.import_module(f"halo_ros.nodes.{exe}")
    assert hasattr(mod, "PARAMS"), f"halo_ros.nodes.{exe} names no PARAMS schema"
    return mod.PARAMS


@pytest.mark.parametrize("exe", EXECUTABLES)
def test_shipped_section_matches_the_schema(exe, config_path):
    raw = yaml.safe_load(config_path.read_text())
    section = raw.get(exe, {}).get("ros__parameters", {})
    schema = _schema(exe)
    built = build(schema, section, exe)            # unknown keys, types, ranges refused
    for name, spec in specs(schema).items():
        assert spec.description, f"{exe}.{name} has no description"
        assert as_values(built)[name] is not None
    assert set(section) <= set(specs(schema))


@dataclass(frozen=True)
class _Demo:
    rate_hz: float = param(200.0, lo=1.0, hi=2000.0, unit="Hz", desc="control rate")
    mode: str = param("land", choices=("land", "cut"), desc="failsafe", runtime=True)
    gains: tuple = param([1.0, 2.0], length=2, desc="two gains", runtime=True)
    count: int = param(3, lo=0, desc="a count")

    def __post_init__(self) -> None:
        if self.gains[0] > self.gains[1]:
            raise ConfigError("demo.gains: first must not exceed second")


def test_build_refuses_bad_values_with_the_key_named():
    assert build(_Demo, {}).rate_hz == 200.0
    assert build(_Demo, {"rate_hz": 100}).rate_hz == 100.0
    cases = [({"rate_hz": math.nan}, "demo.rate_hz: must be finite"),
             ({"rate_hz": 5000.0}, "demo.rate_hz: must be <= 2000.0 Hz"),
             ({"rate_hz": "fast"}, "demo.rate_hz: must be a number"),
             ({"mode": "flip"}, "demo.mode: must be one of land, cut"),
             ({"gains": [1.0]}, "demo.gains: must have 2 entries"),
             ({"count": 1.5}, "demo.count: must be an integer"),
             ({"count": True}, "demo.count: must be a number"),
             ({"gains": [3.0, 1.0]}, "demo.gains: first must not exceed second"),
             ({"colour": 1}, "demo: unknown parameter(s) colour")]
    for values, message in cases:
        with pytest.raises(ConfigError) as err:
            build(_Demo, values, "demo")
        assert message in str(err.value), (values, str(err.value))
        assert "\n" not in str(err.value)


def test_a_change_over_a_base_keeps_the_other_values():
    base = build(_Demo, {"rate_hz": 100.0})
    changed = build(_Demo, {"mode": "cut"}, base=base)
    assert (changed.rate_hz, changed.mode, base.mode) == (100.0, "cut", "land")
    spec = specs(_Demo)["rate_hz"]
    assert spec.describe() == "control rate [Hz] range 1.0 .. 2000.0"
    assert not spec.runtime and specs(_Demo)["mode"].runtime
