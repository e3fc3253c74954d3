"""How the simulated plant differs from the robot block the flight controller uses.

Every field defaults to "no difference". Only the simulator reads these (never the controller):
a real HALO differs from its model by battery, harness, payload, rotor wear and weather, and a
controller that is only right when the simulator agrees with it is not done.

Names match the ``simulator`` node parameters (``plant_mass_scale`` -> ``mass_scale``, ...,
``wind_force`` etc. unchanged). World-level effects (downwash on a carried object, mocap dropouts)
live in :mod:`halo_ros.sim.world`.

Gust model: a sine ``wind_gust_amplitude * sin(2 pi wind_gust_frequency t)`` along the wind
direction (x when there is no steady wind), plus optionally a seeded random gust along the same
direction: first-order Gauss-Markov noise (white noise through a first-order low-pass, the
Dryden spectrum's longitudinal form) of rms ``wind_gust_noise`` N and corner frequency
``wind_gust_frequency`` (1 Hz when that is 0), seeded by the plant seed. The physics is in
:class:`halo_ros.sim.plant.Plant`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from halo_ros.core.config import ConfigError


@dataclass(frozen=True)
class PlantPerturbation:
    """Plant-level differences from the nominal robot. SI units, world frame ENU."""

    mass_scale: float = 1.0                                   # every link mass x this
    extra_masses: tuple[tuple[int, float, float], ...] = ()   # (link 1-based, m along link, kg)
    inertia_scale: float = 1.0                                # ring inertia about its CoG x this
    rotor_gains: tuple[float, ...] = ()                       # actual = commanded x gain; () = 1
    rotor_time_constant: tuple[float, ...] = ()               # s; () = plant default, 1 or n values
    tilt_error: float = 0.0                                   # rad added to every rotor tilt
    wind_force: tuple[float, float, float] = (0.0, 0.0, 0.0)  # N in world, at the CoG
    wind_gust_amplitude: float = 0.0                          # N, along the wind (x if no wind)
    wind_gust_frequency: float = 0.0                          # Hz
    wind_gust_noise: float = 0.0                              # N rms of the random gust

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            flat = [x for item in v for x in (item if isinstance(item, tuple) else (item,))] \
                if isinstance(v, tuple) else [v]
            if not all(isinstance(x, (int, float)) and math.isfinite(x) for x in flat):
                raise ConfigError(f"simulator.{f.name}: must be finite numbers, got {v!r}")
        if self.mass_scale <= 0 or self.inertia_scale <= 0:
            raise ConfigError("simulator.plant_mass_scale / plant_inertia_scale: must be > 0")
        if len(self.wind_force) != 3:
            raise ConfigError(f"simulator.wind_force: must be [x, y, z], got {self.wind_force}")
        for link, _offset, kg in self.extra_masses:
            if int(link) != link or link < 1 or kg < 0:
                raise ConfigError(f"simulator.plant_extra_masses: bad entry "
                                  f"({link}, {_offset}, {kg}): link is 1-based, kg >= 0")
        if any(g < 0 for g in self.rotor_gains) or any(t < 0 for t in self.rotor_time_constant):
            raise ConfigError("simulator.plant_rotor_gains / plant_rotor_time_constant: >= 0")
        if min(self.wind_gust_amplitude, self.wind_gust_frequency, self.wind_gust_noise) < 0:
            raise ConfigError("simulator.wind_gust_amplitude / wind_gust_frequency: >= 0")

    @classmethod
    def from_dict(cls, data: dict[str, object]) -> PlantPerturbation:
        """Build from field names (lists become tuples; ``extra_masses`` may be flat triples).
        Unknown keys raise ConfigError."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"simulator.{unknown[0]}: unknown plant perturbation "
                              f"(known: {', '.join(sorted(known))})")
        kw: dict[str, object] = {}
        for k, v in data.items():
            if k == "extra_masses":
                flat = [x for item in v for x in (item if isinstance(item, (list, tuple))  # type: ignore[union-attr]
                                                  else (item,))]
                if len(flat) % 3:
                    raise ConfigError("simulator.plant_extra_masses: needs triples "
                                      "[link, offset m, kg]")
                kw[k] = tuple((int(flat[i]), float(flat[i + 1]), float(flat[i + 2]))
                              for i in range(0, len(flat), 3))
            elif isinstance(v, (list, tuple)):
                kw[k] = tuple(float(x) for x in v)
            else:
                kw[k] = v
        return cls(**kw)  # type: ignore[arg-type]

    def differences(self) -> dict[str, object]:
        """Field name -> value of every field that differs from its default."""
        d = PlantPerturbation()
        return {f.name: getattr(self, f.name) for f in fields(self)
                if getattr(self, f.name) != getattr(d, f.name)}

    @property
    def is_nominal(self) -> bool:
        """True when the plant equals the model (all defaults)."""
        return self == PlantPerturbation()
