"""ropotter_core.teleop: Xbox controller, keyboard and browser input -> finger PoseTargets and events."""

from ropotter_core.teleop.browser import BrowserInput, BrowserTeleopMessage, parse_browser_message
from ropotter_core.teleop.mapping import TeleopAxes, TeleopEvent, TeleopMapping

__all__ = ["BrowserInput", "BrowserTeleopMessage", "parse_browser_message", "TeleopAxes", "TeleopEvent",
           "TeleopMapping", "XboxController", "XboxLayout", "KeyboardInput"]


def __getattr__(name: str):
    # pygame is imported only by the devices that need it
    if name in ("XboxController", "XboxLayout"):
        from ropotter_core.teleop import gamepad

        return getattr(gamepad, name)
    if name == "KeyboardInput":
        from ropotter_core.teleop.keyboard import KeyboardInput

        return KeyboardInput
    raise AttributeError(name)
