"""ropotter_core.control: the safety layer and the fixed-rate control loop."""

from ropotter_core.control.loop import ControlLoop, LoopStats, RealtimeClock, TickRecord, VirtualClock
from ropotter_core.control.safety import SafetyConfig, SafetyDecision, SafetyLayer, tilt_of

__all__ = ["ControlLoop", "LoopStats", "RealtimeClock", "TickRecord", "VirtualClock", "SafetyConfig",
           "SafetyDecision", "SafetyLayer", "tilt_of"]
