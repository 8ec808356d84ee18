"""The capture rate of a stream, measured from its frames (pure, no I/O).

The labeler's gates and its times (re-initialisation after ``reinit_after_s``, the chain search's
``chain_lost_s``, the boot retries) are converted to frames with the stream's rate. A daemon does not
know the rate of a UDP, serial or CAN source in advance, so ``FrameProcessor`` follows it with this:
the median period over the last frames, from the capture time (``t_capture_us``) and the frame
number of consecutive frames (a gap of a few dropped frames counts as that many periods).
"""

from __future__ import annotations

from collections import deque

import numpy as np

#: Consecutive-frame periods the estimate is the median of.
WINDOW = 64
#: A new estimate is taken every this many periods, once this many are known.
EVERY = 16
#: The rate in use changes only when the estimate is off by more than this fraction (no churn from
#: jitter; a stream switched from 240 to 250 Hz is followed).
TOLERANCE = 0.03
#: Frame-number steps taken as periods: 1 (the next frame) to this (a few dropped in between).
MAX_STEP = 8
#: Rates outside this range (Hz) are not believed.
MIN_HZ, MAX_HZ = 1.0, 100_000.0


class RateEstimator:
    """``observe(frame, t_capture_us)`` once per frame; returns a new rate (Hz) when the stream's
    measured rate differs from ``rate_hz`` by more than ``TOLERANCE``, else None.

    Frames with no capture time (0), a capture clock that did not advance, a frame number that went
    back or jumped more than ``MAX_STEP`` give no period (the next frame starts afresh).
    """

    def __init__(self, rate_hz: float) -> None:
        self.rate_hz = float(rate_hz)
        self._last: tuple[int, int] | None = None
        self._periods: deque[float] = deque(maxlen=WINDOW)
        self._since = 0

    def observe(self, frame: int, t_capture_us: int) -> float | None:
        last = self._last
        self._last = (frame, t_capture_us) if t_capture_us > 0 else None
        if last is None or t_capture_us <= 0:
            return None
        step = frame - last[0]
        dt = t_capture_us - last[1]
        if not (1 <= step <= MAX_STEP) or dt <= 0:
            return None
        self._periods.append(dt / step)
        self._since += 1
        if self._since < EVERY or len(self._periods) < EVERY:
            return None
        self._since = 0
        rate = 1e6 / float(np.median(np.fromiter(self._periods, dtype=np.float64)))
        if not (MIN_HZ <= rate <= MAX_HZ) or abs(rate - self.rate_hz) <= TOLERANCE * self.rate_hz:
            return None
        self.rate_hz = rate
        return rate
