"""Map a camera's hardware clock onto the cell's clock, and vet each frame's timestamp.

A RealSense stamps frames with its own clock (ms since the device started). The cell's clock is
whatever ``t`` the control loop passes to ``CameraSource.frames(t)``. For every frame we know both
the hardware stamp ``h`` and the cell time ``r`` at which we received it; ``r - h`` is the clock
offset plus a transport latency that is always >= 0. So:

- **Offset on first frames**: the offset is the *minimum* of ``r - h`` over the first
  ``n_init`` frames (the frame with the least latency bounds the offset best).
- **Drift tracked**: crystals differ by tens of ppm, i.e. about a millisecond a minute. Frames are
  binned by hardware time into buckets of ``bucket_s``; each bucket keeps its minimum ``r - h``
  (its lower envelope), and a least-squares line through the last ``n_buckets`` minima gives
  ``offset(h) = a + b * h``. ``b`` is the drift (s/s); one past ``max_drift`` is flagged and ignored.
- What stays unobservable is the constant part of the latency (exposure to USB arrival): a frame is
  stamped at the minimum latency seen. ``latency_s`` subtracts a known constant if one was measured.

Timestamps that are not finite, go backwards, or jump by more than ``max_gap_s`` are reported as
problems; the caller drops such frames instead of passing them on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ClockConfig:
    n_init: int = 10
    bucket_s: float = 2.0
    n_buckets: int = 30
    max_drift: float = 1e-3  # 1,000 ppm: far beyond any real crystal
    max_gap_s: float = 5.0
    latency_s: float = 0.0

    def __post_init__(self) -> None:
        if self.n_init < 1:
            raise ValueError(f"clock n_init must be >= 1, got {self.n_init}")
        for name in ("bucket_s", "max_drift", "max_gap_s"):
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0:
                raise ValueError(f"clock {name} must be positive and finite, got {v}")
        if self.n_buckets < 2:
            raise ValueError(f"clock n_buckets must be >= 2, got {self.n_buckets}")
        if not np.isfinite(self.latency_s) or self.latency_s < 0:
            raise ValueError(f"clock latency_s must be >= 0, got {self.latency_s}")


class ClockSync:
    """Hardware seconds -> cell seconds, with an offset from the first frames and a tracked drift."""

    def __init__(self, config: ClockConfig | None = None) -> None:
        self.config = config or ClockConfig()
        self.reset()

    def reset(self) -> None:
        """Forget everything (a reconnected camera restarts its clock)."""
        self._n = 0
        self._offset = np.inf  # min(r - h) so far, used until the drift fit has enough buckets
        self._buckets: list[tuple[float, float]] = []  # (h at the minimum, min r - h), oldest first
        self._bucket_start: float | None = None
        self._a = 0.0
        self._b = 0.0
        self._fitted = False
        self.last_hw: float | None = None
        self.problems: list[str] = []

    @property
    def initialised(self) -> bool:
        return self._n >= self.config.n_init

    @property
    def drift(self) -> float:
        """Estimated drift of the cell clock against the hardware clock (s per s)."""
        return self._b if self._fitted else 0.0

    def check(self, hw_s: float) -> str:
        """Why this hardware time cannot follow the last accepted one ('' if it can)."""
        if not np.isfinite(hw_s):
            return f"bad timestamp {hw_s}"
        if self.last_hw is not None:
            if hw_s <= self.last_hw:
                return f"timestamp out of order ({hw_s:.6f} s after {self.last_hw:.6f} s)"
            if hw_s - self.last_hw > self.config.max_gap_s:
                return f"timestamp jumped {hw_s - self.last_hw:.3f} s (> {self.config.max_gap_s} s)"
        return ""

    def observe(self, hw_s: float, recv_t: float) -> float:
        """Accept a frame stamped ``hw_s`` received at cell time ``recv_t``; return its cell time.

        Raises ValueError (state unchanged) for a timestamp that ``check`` rejects.
        """
        why = self.check(hw_s)
        if why:
            raise ValueError(why)
        if not np.isfinite(recv_t):
            raise ValueError(f"bad receive time {recv_t}")
        self.last_hw = hw_s
        self._n += 1
        d = recv_t - hw_s
        self._offset = min(self._offset, d)
        self._add_to_bucket(hw_s, d)
        return self.map(hw_s)

    def map(self, hw_s: float) -> float:
        """Cell time of hardware time ``hw_s`` under the current estimate."""
        if self._n == 0:
            raise ValueError("clock not initialised: observe a frame first")
        off = self._a + self._b * hw_s if self._fitted else self._offset
        return float(hw_s + off - self.config.latency_s)

    def _add_to_bucket(self, h: float, d: float) -> None:
        c = self.config
        if self._bucket_start is None or h - self._bucket_start >= c.bucket_s:
            self._bucket_start = h
            self._buckets.append((h, d))
            del self._buckets[: -c.n_buckets]
        elif d < self._buckets[-1][1]:
            self._buckets[-1] = (h, d)
        if self._n >= c.n_init and len(self._buckets) >= 3:
            hs, ds = np.array(self._buckets).T
            b, a = np.polyfit(hs - hs[0], ds, 1)
            if abs(b) > c.max_drift:
                self.problems.append(
                    f"clock drift {b * 1e6:.0f} ppm beyond {c.max_drift * 1e6:.0f} ppm: ignored"
                )
                return
            # lower envelope: shift the line down so no bucket minimum lies below it
            a -= max(0.0, float(np.max(a + b * (hs - hs[0]) - ds)))
            self._a, self._b, self._fitted = a - b * hs[0], b, True
