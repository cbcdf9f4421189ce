"""The flight battery of a simulated Qball-X4, as the DAQ's power module sees it.

A LiPo pack of ``cells`` cells in series and ``capacity_mah`` (the Qball-X4 carries two
3-cell 2500 mAh packs in parallel: 3S, 5000 mAh by default). Per 5 ms step:

* current I = ``avionics_a`` + sum over the motors of ``motor_max_a`` (v_r / v_max)^1.5
  (the thrust of a fixed-pitch propeller goes as the square of its speed, the power
  as the cube, so the current at a roughly constant voltage goes as thrust^1.5);
* state of charge: dSoC/dt = -I / capacity (coulomb counting);
* terminal voltage V = cells * OCV(SoC) - I * ``r_internal_ohm``: the sag under load
  that makes a low pack collapse when the vehicle climbs. OCV is a typical LiPo
  resting-voltage curve (4.20 V full, 3.50 V at 5 %, 3.30 V empty).

The DAQ reports V and I (BATTERY_STATUS, protocol/daq.py) at ``report_hz``, quantised
to 1 mV and 10 mA as MAVLink carries them; it does not know the charge: the vehicle
estimates it from the voltage (onboard/battery.py).
"""

from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import dataclass

#: resting (open-circuit) voltage per cell against state of charge, a typical LiPo curve
OCV_SOC = (0.0, 0.05, 0.10, 0.20, 0.30, 0.40, 0.50, 0.60, 0.70, 0.80, 0.90, 1.00)
OCV_V = (3.30, 3.50, 3.60, 3.68, 3.73, 3.77, 3.80, 3.84, 3.90, 3.97, 4.07, 4.20)


def ocv(soc: float) -> float:
    """Open-circuit cell voltage at ``soc`` (0..1, clamped), linear between table points."""
    s = min(max(soc, 0.0), 1.0)
    i = min(bisect_right(OCV_SOC, s), len(OCV_SOC) - 1)
    s0, s1, v0, v1 = OCV_SOC[i - 1], OCV_SOC[i], OCV_V[i - 1], OCV_V[i]
    return v0 + (v1 - v0) * (s - s0) / (s1 - s0)


@dataclass(frozen=True)
class BatterySpec:
    """``[battery]`` of the sitl world file (sitl/config.py)."""

    enabled: bool = True
    cells: int = 3
    capacity_mah: float = 5000.0
    initial_soc: float = 1.0          # state of charge at start, 0..1
    r_internal_ohm: float = 0.03      # pack resistance: the sag is I * R
    avionics_a: float = 0.6           # DAQ, computer, radios, sensors
    motor_max_a: float = 15.0         # one motor's current at v_r = v_max
    pwm_max: float = 0.1              # v_max (QballParams.pwm_max)
    report_hz: float = 10.0           # BATTERY_STATUS rate on the DAQ link

    def validate(self) -> None:
        bad = []
        if not (isinstance(self.cells, int) and 1 <= self.cells <= 12):
            bad.append("cells (1..12)")
        for name in ("capacity_mah", "pwm_max"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                bad.append(f"{name} (> 0)")
        for name in ("r_internal_ohm", "avionics_a", "motor_max_a"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                bad.append(f"{name} (>= 0)")
        if not (math.isfinite(self.initial_soc) and 0.0 <= self.initial_soc <= 1.0):
            bad.append("initial_soc (0..1)")
        if not (math.isfinite(self.report_hz) and 0 < self.report_hz <= 200):
            bad.append("report_hz (0..200]")
        if bad:
            raise ValueError("invalid battery: " + ", ".join(bad))


class Battery:
    """One vehicle's pack: ``step(pwm, dt)`` drains it, ``voltage``/``current`` read it."""

    def __init__(self, spec: BatterySpec = BatterySpec()):
        self.spec = spec
        self.soc = spec.initial_soc
        self.current = spec.avionics_a
        self.consumed_mah = 0.0

    def load_current(self, pwm) -> float:
        s = self.spec
        return s.avionics_a + s.motor_max_a * sum(
            (min(max(v, 0.0), s.pwm_max) / s.pwm_max) ** 1.5 for v in pwm)

    def step(self, pwm, dt: float) -> None:
        """Draw the current of ``pwm`` (four motor commands) for ``dt`` seconds."""
        self.current = i = self.load_current(pwm)
        mah = i * dt / 3.6
        self.consumed_mah += mah
        self.soc = max(0.0, self.soc - mah / self.spec.capacity_mah)

    @property
    def voltage(self) -> float:
        s = self.spec
        return max(0.0, s.cells * ocv(self.soc) - self.current * s.r_internal_ohm)
