"""Plausibility checks on DAQ sensor frames, before the pipeline sees them.

A frame with valid CRC can still be absurd (a corrupted DAQ, a fuzzer, a stranger on the
link): the decoders only refuse non-finite values. Two kinds of absurd frames would do
lasting harm, and are dropped here (counted, logged at most once a second):

* IMU values no sensor produces (specific force above ``ACCEL_MAX_MPS2``, rates above
  ``GYRO_MAX_RADPS``, field above ``MAG_MAX_GAUSS``): one such frame would drive the
  filters to inf/NaN for good. A motion-capture position beyond ``POS_MAX_M`` only marks
  that frame's motion capture invalid, as the decoders do for a bad quaternion.
* a time stamp more than ``MAX_STEP_US`` ahead of the last frame: the pipeline ignores
  frames older than the newest it has seen, so one frame stamped weeks ahead would make
  the vehicle ignore every real frame after it. A jump is accepted only when the next
  frame confirms it (continues from it within ``MAX_STEP_US``): a DAQ that really paused
  resumes after one frame.

Frames at or before the last time stamp are passed on: the pipeline answers a repeated
frame again (lockstep resends) and ignores older ones. The limits are far outside what
the Qball's sensors (ADIS16405: 18 g, 350 deg/s) or the sitl's models produce.
"""

from __future__ import annotations

import logging
import math
import time
from typing import Optional

from protocol.daq import SensorFrame

log = logging.getLogger("onboard.frames")

ACCEL_MAX_MPS2 = 1000.0
GYRO_MAX_RADPS = 100.0
MAG_MAX_GAUSS = 100.0
POS_MAX_M = 1.0e6
MAX_STEP_US = 1_000_000


def _within(limit: float, *xs: float) -> bool:
    return all(-limit <= x <= limit for x in xs)     # False for NaN


class FrameGuard:
    def __init__(self) -> None:
        self.last_usec: Optional[int] = None
        self._jump: Optional[int] = None
        self.rejected_values = 0
        self.rejected_time = 0
        self.mocap_dropped = 0
        self._warned = -math.inf
        self._unreported = 0

    @property
    def rejected(self) -> int:
        return self.rejected_values + self.rejected_time

    def accept(self, f: SensorFrame) -> bool:
        """True if ``f`` may go to the pipeline (its motion capture may have been marked invalid)."""
        if not (_within(ACCEL_MAX_MPS2, *f.accel) and _within(GYRO_MAX_RADPS, *f.gyro)
                and _within(MAG_MAX_GAUSS, *f.mag)):
            self.rejected_values += 1
            return self._refuse(f, "IMU values out of range")
        if f.mocap_valid and not _within(POS_MAX_M, *f.mocap_p):
            f.mocap_valid = False
            self.mocap_dropped += 1
        t = f.time_usec
        last = self.last_usec
        if last is not None and t - last > MAX_STEP_US:
            jump, self._jump = self._jump, t
            if jump is None or not 0 < t - jump <= MAX_STEP_US:
                self.rejected_time += 1
                return self._refuse(f, f"time jumps {(t - last) * 1e-6:.3g} s ahead")
            log.warning("DAQ time jumped %.3f s ahead and continued: following it", (t - last) * 1e-6)
        if last is None or t > last:
            self.last_usec = t
            self._jump = None
        return True

    def _refuse(self, f: SensorFrame, why: str) -> bool:
        self._unreported += 1
        now = time.monotonic()
        if now - self._warned >= 1.0:
            more = f" (and {self._unreported - 1} more since the last report)" if self._unreported > 1 else ""
            log.warning("DAQ sensor frame t=%d us rejected: %s%s", f.time_usec, why, more)
            self._warned, self._unreported = now, 0
        return False
