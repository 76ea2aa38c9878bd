"""ropotter_core.robot: FR3 + finger kinematics (pinocchio) and the robot backends (kinematic sim, franky)."""

from ropotter_core.robot.kinematics import (
    READY_Q,
    START_POSITION,
    FR3Kinematics,
    IKResult,
    default_T_W_B,
    fr3_urdf_path,
)
from ropotter_core.robot.sim_backend import KinematicSimBackend

__all__ = ["READY_Q", "START_POSITION", "FR3Kinematics", "IKResult", "default_T_W_B", "fr3_urdf_path", "KinematicSimBackend",
           "FrankyBackend", "EmbeddedFrankySim"]


def __getattr__(name: str):
    # franky-control is an optional dependency ([hw]/[dev]): import it only when asked for
    if name == "FrankyBackend":
        from ropotter_core.robot.franky_backend import FrankyBackend

        return FrankyBackend
    if name == "EmbeddedFrankySim":
        from ropotter_core.robot.franky_sim_server import EmbeddedFrankySim

        return EmbeddedFrankySim
    raise AttributeError(name)
