"""Shared teleop nouns: stick/trigger axes, operator events, and axes -> finger pose deltas.

Every device (Xbox controller, keyboard, browser) reduces to ``TeleopAxes`` plus discrete
``TeleopEvent``s; ``TeleopMapping.apply`` turns axes into a pose delta scaled by speed and elapsed time.
Translation is in W (x, y from the left stick, z from the triggers); tilt is a rotation about W's
horizontal axes (right stick), applied on the left so the finger tilts the way the stick points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from ropotter_core.types import Pose, PoseTarget

EVENT_KINDS = ("start_recording", "stop_recording", "discard_recording", "estop", "reset_estop",
               "device_added", "device_removed")


@dataclass(frozen=True)
class TeleopEvent:
    """A discrete operator action the caller handles (recorder, e-stop, console)."""

    kind: str
    t: float
    source: str
    detail: str = ""

    def __post_init__(self) -> None:
        if self.kind not in EVENT_KINDS:
            raise ValueError(f"unknown teleop event {self.kind!r}; expected one of {EVENT_KINDS}")


@dataclass(frozen=True)
class TeleopAxes:
    """Normalised inputs: sticks in [-1, 1] (x right, y forward), triggers in [0, 1]."""

    lx: float = 0.0
    ly: float = 0.0
    rx: float = 0.0
    ry: float = 0.0
    lt: float = 0.0
    rt: float = 0.0

    def __post_init__(self) -> None:
        for name in ("lx", "ly", "rx", "ry", "lt", "rt"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v):
                raise ValueError(f"axis {name} must be a finite number, got {v!r}")
            lo = 0.0 if name in ("lt", "rt") else -1.0
            if not (lo - 1e-6 <= v <= 1.0 + 1e-6):
                raise ValueError(f"axis {name} must be in [{lo:g}, 1], got {v}")

    @property
    def idle(self) -> bool:
        return all(abs(getattr(self, n)) < 1e-9 for n in ("lx", "ly", "rx", "ry", "lt", "rt"))


def deadzone(v: float, dz: float) -> float:
    """Zero inside ``dz``, then rescaled so full deflection is still 1."""
    a = abs(v)
    if a <= dz:
        return 0.0
    return math.copysign(min(1.0, (a - dz) / (1.0 - dz)), v)


@dataclass(frozen=True)
class TeleopMapping:
    """Speeds at full deflection and the stick dead zone.

    Left stick x -> +x in W, left stick forward -> +y, right trigger -> down (-z, into the clay),
    left trigger -> up (+z); right stick x -> tilt the finger tip towards +x (rotation about W's y),
    right stick forward -> tip towards +y (rotation about W's -x).
    """

    linear_speed: float = 0.05  # m/s at full stick
    vertical_speed: float = 0.03  # m/s at full trigger
    tilt_speed: float = math.radians(30.0)  # rad/s at full stick
    deadzone: float = 0.12
    max_dt: float = 0.1  # a gap longer than this integrates as this (no jumps after a stall)

    def __post_init__(self) -> None:
        for name in ("linear_speed", "vertical_speed", "tilt_speed", "max_dt"):
            v = getattr(self, name)
            if not math.isfinite(v) or v <= 0:
                raise ValueError(f"teleop {name} must be positive, got {v}")
        if not (0.0 <= self.deadzone < 1.0):
            raise ValueError(f"teleop deadzone must be in [0, 1), got {self.deadzone}")

    def apply(self, current: Pose, axes: TeleopAxes, dt: float) -> Pose:
        """The pose ``dt`` seconds of this input away from ``current``."""
        dt = min(max(0.0, float(dt)), self.max_dt)
        dz = self.deadzone
        lx, ly = deadzone(axes.lx, dz), deadzone(axes.ly, dz)
        rx, ry = deadzone(axes.rx, dz), deadzone(axes.ry, dz)
        vz = (deadzone(axes.lt, dz) - deadzone(axes.rt, dz)) * self.vertical_speed
        v = np.array([lx * self.linear_speed, ly * self.linear_speed, vz])
        # the tip is the lower end: tilting the axis top towards -x swings the tip towards +x
        w = np.array([ry * self.tilt_speed, -rx * self.tilt_speed, 0.0])
        rot = Rotation.from_rotvec(w * dt) * current.rotation
        return Pose.from_rotation(current.position + v * dt, rot)


class AxesIntegrator:
    """Turns a stream of axes into PoseTargets: integrates from the caller's current pose."""

    def __init__(self, mapping: TeleopMapping, source: str) -> None:
        self.mapping = mapping
        self.source = source
        self._last_t: float | None = None

    def reset(self) -> None:
        self._last_t = None

    def step(self, current: Pose, axes: TeleopAxes, t: float) -> PoseTarget:
        dt = 0.0 if self._last_t is None else t - self._last_t
        self._last_t = t
        return PoseTarget(self.mapping.apply(current, axes, dt), self.source, t)
