"""The vehicle's estimate of its battery charge, from what the DAQ's power module measures.

The DAQ reports the pack voltage V and current I (BATTERY_STATUS in the sensor frames,
protocol/daq.py); it does not know the charge. As PX4 does, the vehicle compensates the
sag under load with the pack's internal resistance (``BAT_R_INTERNAL``), divides by the
cell count (``BAT_N_CELLS``) and reads the state of charge off a LiPo resting-voltage
curve, then low-pass filters it (``tau_s``), so a climb's sag does not read as an empty
pack and a landing's recovery does not read as a full one. Only sensor time is used.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import dataclass
from typing import Optional

#: resting cell voltage against state of charge: a typical LiPo curve (the same shape the
#: sitl's battery has by default; a real pack's curve can differ by a few per cent)
OCV_SOC = (0.0, 0.05, 0.10, 0.20, 0.30, 0.40, 0.50, 0.60, 0.70, 0.80, 0.90, 1.00)
OCV_V = (3.30, 3.50, 3.60, 3.68, 3.73, 3.77, 3.80, 3.84, 3.90, 3.97, 4.07, 4.20)


def soc_from_cell_voltage(v: float) -> float:
    """The state of charge (0..1) of a resting cell at voltage ``v`` (inverse of the curve)."""
    if v <= OCV_V[0]:
        return 0.0
    if v >= OCV_V[-1]:
        return 1.0
    i = bisect_right(OCV_V, v)
    v0, v1, s0, s1 = OCV_V[i - 1], OCV_V[i], OCV_SOC[i - 1], OCV_SOC[i]
    return s0 + (s1 - s0) * (v - v0) / (v1 - v0)


@dataclass
class BatteryParams:
    cells: int = 3                  # BAT_N_CELLS
    r_internal_ohm: float = 0.03    # BAT_R_INTERNAL
    tau_s: float = 2.0              # low-pass time constant of the estimate


class BatteryMonitor:
    """``update(t, V, I)`` per reading; ``remaining`` (0..1) or None before the first one."""

    def __init__(self, params: Optional[BatteryParams] = None):
        self.params = params or BatteryParams()
        self.remaining: Optional[float] = None
        self.voltage = math.nan
        self.current = math.nan
        self.t_last: Optional[float] = None

    def update(self, t: float, volts: float, amps: float) -> Optional[float]:
        p = self.params
        if not math.isfinite(volts) or volts <= 0:
            return self.remaining
        self.voltage, self.current = volts, amps
        i = amps if math.isfinite(amps) and amps > 0 else 0.0
        raw = soc_from_cell_voltage((volts + i * p.r_internal_ohm) / max(1, int(p.cells)))
        if self.remaining is None or self.t_last is None:
            self.remaining = raw
        else:
            dt = min(max(t - self.t_last, 0.0), 1.0)
            self.remaining += (raw - self.remaining) * min(1.0, dt / p.tau_s)
        self.t_last = t
        return self.remaining
