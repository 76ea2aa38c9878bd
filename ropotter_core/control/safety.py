"""The safety layer between every input source and every robot backend.

Whatever proposes a finger pose (gamepad, keyboard, browser, policy, scripted expert), the command that
reaches the arm has passed ``SafetyLayer.filter``: a workspace box around the wheel, the finger's lowest
point above the wheel surface, a tilt limit from vertical, a maximum linear and angular step per tick
(speed x dt), an e-stop that latches until reset, and a dead-man that holds the arm when the input has
been silent for more than 200 ms. Bad commands are clamped or refused, never passed on, and every
intervention is a human-readable reason (logged, and returned to the caller for the console).

franky-sim enforces none of this, and the real FR3's own limits are a last resort (a reflex), so this
layer is what keeps commands inside the limits on both.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from ropotter_core.types import FingerGeometry, Pose, PoseTarget

log = logging.getLogger(__name__)

Z_UP = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class SafetyConfig:
    """Limits on the finger frame F in W (SI units). The box bounds F's origin (the tip centre)."""

    box_min: tuple[float, float, float] = (-0.12, -0.12, 0.0)
    box_max: tuple[float, float, float] = (0.12, 0.12, 0.25)
    floor_margin: float = 0.002  # the finger's lowest point stays this far above the wheel surface
    max_tilt: float = math.radians(35.0)  # angle between the finger axis and vertical
    max_linear_speed: float = 0.10  # m/s
    max_angular_speed: float = math.radians(60.0)  # rad/s
    max_step: float = 0.005  # m per tick, whatever dt says
    max_angle_step: float = math.radians(5.0)  # rad per tick
    deadman_timeout: float = 0.2  # s of input silence before holding

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.box_min, float), np.asarray(self.box_max, float)
        if lo.shape != (3,) or hi.shape != (3,) or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError("box_min and box_max must be 3 finite numbers each")
        if np.any(lo >= hi):
            raise ValueError(f"box_min must be below box_max on every axis, got {lo.tolist()} / {hi.tolist()}")
        for name in ("floor_margin", "max_tilt", "max_linear_speed", "max_angular_speed", "max_step",
                     "max_angle_step", "deadman_timeout"):
            v = getattr(self, name)
            if not math.isfinite(v) or v < 0 or (v == 0 and name != "floor_margin"):
                raise ValueError(f"safety {name} must be positive and finite, got {v}")
        if self.max_tilt >= math.pi / 2:
            raise ValueError(f"max_tilt must be below 90 deg, got {math.degrees(self.max_tilt):.1f} deg")


@dataclass(frozen=True)
class SafetyDecision:
    """What the safety layer lets through this tick.

    ``pose`` is the pose to command (None: send nothing new; the arm holds its last safe command or is
    stopped). ``reasons`` lists every clamp/refusal; ``held`` is True while the dead-man holds,
    ``estopped`` while the e-stop is latched, ``stop_now`` on the tick the e-stop engaged.
    """

    pose: Pose | None
    reasons: tuple[str, ...] = ()
    held: bool = False
    estopped: bool = False
    stop_now: bool = False
    source: str = ""


def tilt_of(pose: Pose) -> float:
    """Angle (rad) between the finger axis and vertical (0 = pointing straight down)."""
    z = pose.rotation.as_matrix()[:, 2]
    return float(np.arccos(np.clip(z[2], -1.0, 1.0)))


class SafetyLayer:
    """Stateful filter: remembers the last safe command, the e-stop latch and when input was last heard."""

    def __init__(self, config: SafetyConfig | None = None, finger: FingerGeometry | None = None) -> None:
        self.config = config or SafetyConfig()
        self.finger = finger or FingerGeometry()
        c = self.config
        self._lo = np.asarray(c.box_min, float).copy()
        self._hi = np.asarray(c.box_max, float).copy()
        self._lo[2] = max(self._lo[2], c.floor_margin + self.finger.radius)
        if self._lo[2] >= self._hi[2]:
            raise ValueError("the box's top is below the lowest allowed finger height")
        self.last_command: Pose | None = None
        self.last_input_t: float | None = None
        self.estopped = False
        self.estop_reason = ""
        self._estop_pending = False
        self._last_t: float | None = None

    # -- limits -----------------------------------------------------------------------------------
    def lowest_point_z(self, pose: Pose) -> float:
        """z of the finger's lowest point in W (capsule: lower axis end minus radius)."""
        a, b = self.finger.segment(pose)
        return float(min(a[2], b[2]) - self.finger.radius)

    def violations(self, pose: Pose, tol: float = 1e-6) -> list[str]:
        """Static limits a pose breaks (box, floor, tilt): empty when the pose is allowed."""
        out = []
        p = pose.position
        if np.any(p < self._lo - tol) or np.any(p > self._hi + tol):
            out.append(f"outside workspace box: {np.round(p * 1e3, 1).tolist()} mm")
        if self.lowest_point_z(pose) < self.config.floor_margin - tol:
            out.append(f"finger below the wheel surface: lowest point {self.lowest_point_z(pose) * 1e3:.1f} mm")
        if tilt_of(pose) > self.config.max_tilt + tol:
            out.append(f"tilt {math.degrees(tilt_of(pose)):.1f} deg > {math.degrees(self.config.max_tilt):.1f} deg")
        return out

    def clamp_static(self, pose: Pose) -> tuple[Pose, list[str]]:
        """The nearest allowed pose for the static limits, and what was changed."""
        reasons = []
        rot = pose.rotation
        tilt = tilt_of(pose)
        if tilt > self.config.max_tilt:
            # rotate about the horizontal axis that brings the finger axis back to max_tilt
            z = rot.as_matrix()[:, 2]
            axis = np.cross(z, Z_UP)
            n = np.linalg.norm(axis)
            axis = axis / n if n > 1e-9 else np.array([1.0, 0.0, 0.0])
            rot = Rotation.from_rotvec(axis * (tilt - self.config.max_tilt)) * rot
            reasons.append(f"tilt clamped {math.degrees(tilt):.1f} -> {math.degrees(self.config.max_tilt):.1f} deg")
        p = np.clip(pose.position, self._lo, self._hi)
        if np.any(p != pose.position):
            axes = "".join(a for a, d in zip("xyz", p != pose.position, strict=True) if d)
            reasons.append(f"position clamped to the workspace box on {axes}")
        candidate = Pose.from_rotation(p, rot)
        low = self.lowest_point_z(candidate)
        if low < self.config.floor_margin:  # only when tilt > 90 deg could the top be lower; kept general
            p = p + np.array([0.0, 0.0, self.config.floor_margin - low])
            candidate = Pose.from_rotation(p, rot)
            reasons.append("raised above the wheel surface")
        return candidate, reasons

    def limit_step(self, target: Pose, start: Pose, dt: float) -> tuple[Pose, list[str]]:
        """Limit the motion from ``start`` to ``target`` to this tick's linear and angular budget."""
        c = self.config
        reasons = []
        max_lin = min(c.max_step, c.max_linear_speed * dt)
        max_ang = min(c.max_angle_step, c.max_angular_speed * dt)
        d = target.position - start.position
        dist = float(np.linalg.norm(d))
        p = target.position
        if dist > max_lin:
            p = start.position + d * (max_lin / dist)
            reasons.append(f"step limited {dist * 1e3:.1f} -> {max_lin * 1e3:.1f} mm")
        r0, r1 = start.rotation, target.rotation
        ang = float((r0.inv() * r1).magnitude())
        rot = r1
        if ang > max_ang:
            rot = Slerp([0.0, 1.0], Rotation.concatenate([r0, r1]))([max_ang / ang])[0]
            reasons.append(f"rotation limited {math.degrees(ang):.1f} -> {math.degrees(max_ang):.1f} deg")
        return Pose.from_rotation(p, rot), reasons

    # -- e-stop -----------------------------------------------------------------------------------
    def estop(self, reason: str = "e-stop") -> None:
        """Latch the e-stop: nothing moves until ``reset_estop``."""
        if not self.estopped:
            log.warning("E-STOP: %s", reason)
            self._estop_pending = True
        self.estopped = True
        self.estop_reason = reason

    def reset_estop(self, current: Pose | None = None) -> None:
        """Release the latch; motion restarts from ``current`` (the measured pose), never from a stale command."""
        self.estopped = False
        self.estop_reason = ""
        self._estop_pending = False
        self.last_command = current
        self.last_input_t = None

    # -- the filter -------------------------------------------------------------------------------
    def filter(self, target: PoseTarget | None, current: Pose, t: float) -> SafetyDecision:
        """One tick: ``target`` from the input (None = silent), ``current`` measured finger pose, time t."""
        if not isinstance(current, Pose):
            raise ValueError(f"current must be the measured finger Pose, got {type(current).__name__}")
        if not math.isfinite(t):
            raise ValueError(f"t must be finite, got {t}")
        dt = 0.0 if self._last_t is None else max(0.0, t - self._last_t)
        self._last_t = t
        if self.last_command is None:
            self.last_command, _ = self.clamp_static(current)
        if self.estopped:
            stop_now = self._estop_pending
            self._estop_pending = False
            self.last_command = current
            return SafetyDecision(None, (f"e-stop latched: {self.estop_reason}",), estopped=True, stop_now=stop_now)
        reasons: list[str] = []
        if target is not None and not isinstance(target, PoseTarget):
            reasons.append(f"refused: not a PoseTarget ({type(target).__name__})")
            target = None
        if target is not None and not math.isfinite(target.t):
            reasons.append("refused: target time is not finite")
            target = None
        if target is None:
            silent = t - self.last_input_t if self.last_input_t is not None else math.inf
            if silent > self.config.deadman_timeout:
                reasons.append(f"dead-man: no input for {min(silent, 999.0) * 1e3:.0f} ms, holding")
                self._log(reasons)
                return SafetyDecision(None, tuple(reasons), held=True)
            self._log(reasons)
            return SafetyDecision(None, tuple(reasons))
        self.last_input_t = t
        pose, r1 = self.clamp_static(target.pose)
        pose, r2 = self.limit_step(pose, self.last_command, dt)
        # the step start is itself allowed and the box/tilt sets are convex along the interpolation,
        # but re-clamp so rounding can never leave the limits
        pose, r3 = self.clamp_static(pose)
        reasons += r1 + r2 + r3
        self.last_command = pose
        self._log(reasons)
        return SafetyDecision(pose, tuple(reasons), source=target.source)

    def _log(self, reasons: list[str]) -> None:
        for r in reasons:
            log.info("safety: %s", r)
