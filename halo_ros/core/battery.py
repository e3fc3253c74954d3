"""Flight-pack monitoring: is the battery good enough to take off, to go on flying?

The input is the pack voltage (V) the hardware bridge publishes on ``battery`` at each ESC
telemetry frame (the mean of the ESCs' input voltages: they hang on one pack). Under load a
LiPo's voltage sags with the current, so one sample says little: the voltage is low-pass
filtered (first order, time constant ``filter_time`` s, on receipt times; a sample received
before the newest one means the clock went back, a restarted simulation: the filter starts
again on it; after a silence longer than :data:`BATTERY_TIMEOUT` a sample weighs as one
sample of the stream, its last interval) and the filtered
value is judged per cell (``cells`` in series, ``robot.battery_cells``) against two
thresholds, as flight stacks do:

- below ``warn_cell``: *low*. Arming is refused (a pack that is low on the ground is empty in
  the air); in flight it is reported once and shown.
- below ``land_cell``: *critical*. In flight the controller lands where it is
  (``battery_low`` fault).
- above :data:`CELL_MAX` a cell: *mismatch*: no LiPo cell holds that, so ``cells`` is wrong
  (a 6S pack read as 4S would never be low). Arming is refused.

A voltage that is not finite or not positive (an ESC without voltage sensing) is not a
measurement: it is counted and ignored. A sample farther than :data:`CELL_STEP` a cell from
the filtered voltage enters the filter clipped to that distance: one glitch of the telemetry
(1e30 V, 0.5 V) moves it by at most its weight times ``CELL_STEP``, where it would hide a
critical pack for minutes or make a low one critical at once; a real change of the pack goes
through (more slowly when it is a larger step). A filtered voltage above twice ``CELL_MAX`` a
cell (the filter started on such a glitch) starts again on the next sample. Without a sample
for :data:`BATTERY_TIMEOUT` s the state is *unknown* (shown, nothing refused: the telemetry is
not a flight input). ``cells`` 0 turns the monitor off. With ``resistance`` > 0 (ohm, the
pack's and its wiring's) a sample is taken with the load sag, resistance x the pack current,
added back: a healthy pack under a hard climb is not judged empty (as PX4's
``BAT_R_INTERNAL``). Pure: time is an argument (s, any monotonic base).
"""

from __future__ import annotations

import math

from halo_ros.core.clock import sample_age

#: V per LiPo cell at full charge (a simulated pack's open-circuit voltage at 100 %)
CELL_FULL = 4.2
#: V per LiPo cell at 0 % (a simulated pack's open-circuit voltage when empty)
CELL_EMPTY = 3.0
#: V per cell above which the pack cannot have ``cells`` cells (a LiHV cell is full at 4.35 V)
CELL_MAX = 4.45
#: V per cell a sample enters the filter at most away from the filtered voltage (a LiPo's
#: load sag is a few tenths of a volt a cell)
CELL_STEP = 1.0
#: s without a battery sample after which the state is "unknown"
BATTERY_TIMEOUT = 2.0

OFF, UNKNOWN, GOOD, LOW, CRITICAL, MISMATCH = "off", "unknown", "ok", "low", "critical", \
    "mismatch"
#: what :meth:`BatteryMonitor.sample` did with a sample it did not take as it came
UNMEASURED, CLIPPED = "not a measurement (not finite or not positive)", "clipped"


class BatteryMonitor:
    """The filtered pack voltage and its state (module docstring)."""

    def __init__(self, cells: int, warn_cell: float, land_cell: float,
                 filter_time: float, resistance: float = 0.0) -> None:
        self.configure(cells, warn_cell, land_cell, filter_time, resistance)
        self.voltage = math.nan   # V, filtered (sag added back)
        self.last = math.nan      # V, the newest sample as measured
        self.current = math.nan   # A, the newest sample's pack current
        self.time: float | None = None  # receipt s of the newest sample
        self.period = math.nan    # s between the last two samples (within BATTERY_TIMEOUT)
        self.unmeasured = 0       # samples ignored (not finite or not positive)
        self.clipped = 0          # samples that entered the filter clipped to CELL_STEP

    def configure(self, cells: int, warn_cell: float, land_cell: float,
                  filter_time: float, resistance: float = 0.0) -> None:
        """The cell count, the thresholds (V a cell), the filter time (s) and the resistance
        (ohm: the load sag resistance x current is added back); the filtered voltage goes
        on."""
        self.cells = cells
        self.warn_cell, self.land_cell, self.filter_time = warn_cell, land_cell, filter_time
        self.resistance = resistance

    def sample(self, now: float, volts: float, current: float = math.nan) -> str:
        """One pack voltage (V) and current (A, NaN: not measured) received at ``now`` (s);
        the filter takes ``volts + resistance x current`` (a current that is not finite or
        is negative adds nothing). Returns "", :data:`UNMEASURED` (not taken) or
        :data:`CLIPPED` (taken clipped to ``CELL_STEP`` a cell); each counted."""
        if not (math.isfinite(volts) and volts > 0.0):
            self.unmeasured += 1
            return UNMEASURED
        took = ""
        self.last, self.current = volts, current
        if self.resistance > 0.0 and math.isfinite(current) and current > 0.0:
            volts += self.resistance * current
        if self.time is None or now < self.time or not math.isfinite(self.voltage) \
                or self.filter_time <= 0.0 or self.voltage > 2.0 * self.cells * CELL_MAX:
            self.voltage = volts  # (the clock went back; a filter started on a glitch)
        else:
            dt = now - self.time
            if dt > BATTERY_TIMEOUT:  # back after a silence: one sample, not the whole gap
                dt = self.period if math.isfinite(self.period) else BATTERY_TIMEOUT
            elif dt > 0.0:
                self.period = dt
            a = 1.0 - math.exp(-dt / self.filter_time)
            step = volts - self.voltage
            if self.cells > 0:
                band = self.cells * CELL_STEP
                if abs(step) > band:
                    step = math.copysign(band, step)
                    self.clipped += 1
                    took = CLIPPED
            self.voltage += step * a
        self.time = now
        return took

    @property
    def warn_voltage(self) -> float:
        """V of the whole pack below which it is low."""
        return self.cells * self.warn_cell

    @property
    def land_voltage(self) -> float:
        """V of the whole pack below which it is critical."""
        return self.cells * self.land_cell

    def state(self, now: float) -> str:
        """``off``, ``unknown``, ``ok``, ``low``, ``critical`` or ``mismatch`` at ``now``."""
        if self.cells <= 0:
            return OFF
        if sample_age(now, self.time) > BATTERY_TIMEOUT:  # (inf: none, or the clock went back)
            return UNKNOWN
        if self.voltage > self.cells * CELL_MAX:
            return MISMATCH
        if self.voltage < self.land_voltage:
            return CRITICAL
        if self.voltage < self.warn_voltage:
            return LOW
        return GOOD

    def describe(self) -> str:
        """``20.412 V (3.40 V a cell over 6)``: the filtered voltage."""
        per = self.voltage / self.cells if self.cells > 0 else math.nan
        return f"{self.voltage:.3f} V ({per:.2f} V a cell over {self.cells})"
