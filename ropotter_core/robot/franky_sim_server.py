"""An embedded franky-sim server (MuJoCo FR3 speaking the libfranka protocol) for tests, benchmarks and
a console without hardware: ``with EmbeddedFrankySim() as sim: FrankyBackend(sim.hostname)``.

The server binds the first free 127.x.y.z loopback address and runs its 1 kHz loop in a daemon thread.
``inject_reflex()`` makes the server abort the running motion with a ``kReflexAborted`` reply, which is
exactly what a real FR3 sends after a reflex; franky-sim never does this by itself.

Close every client (``FrankyBackend.close()``, and drop any ``franky.Robot`` handle) before ``stop()``:
a healthy ``franky.Robot`` whose server vanished blocks in its destructor.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from ropotter_core.robot.kinematics import READY_Q


class EmbeddedFrankySim:
    """Start/stop franky-sim in-process; ``hostname`` is what franky.Robot connects to."""

    def __init__(self, initial_q: np.ndarray | None = None) -> None:
        q = np.asarray(READY_Q if initial_q is None else initial_q, dtype=float).reshape(-1)
        if q.shape != (7,) or not np.all(np.isfinite(q)):
            raise ValueError(f"initial_q must be 7 finite joint angles, got {q.tolist()}")
        self.initial_q = q
        self.hostname: str | None = None
        self._sim = None
        self._server = None
        self._robot = None
        self._reflex_pending = threading.Event()

    def start(self) -> str:
        from franky_sim import SimulationServer
        from franky_sim.mujoco_simulator import MujocoSimulator

        if self._server is not None:
            return self.hostname
        sim = MujocoSimulator()
        sim.init()
        robot = sim.add_robot(initial_q=tuple(self.initial_q))
        server = SimulationServer(sim)
        server.init()
        sim.register_pre_step_callback(self._maybe_reflex)
        server.run_async()
        self._sim, self._server, self._robot = sim, server, robot
        self.hostname = robot.hostname
        return self.hostname

    def stop(self) -> None:
        """Shut the server down (a connected client sees a lost connection)."""
        if self._server is not None:
            self._server.cleanup()
        self._server = None

    def pause(self, seconds: float) -> None:
        """Stop the server loop for ``seconds`` (no state packets: a stalled link), then resume."""
        s = self._server
        s.running = False
        s.async_thread.join()
        time.sleep(seconds)
        s.run_async()

    def inject_reflex(self, timeout: float = 2.0) -> bool:
        """Abort the current motion with a reflex at the next 1 ms step; True once it was sent."""
        self._reflex_pending.set()
        t_end = time.monotonic() + timeout
        while self._reflex_pending.is_set() and time.monotonic() < t_end:
            time.sleep(0.002)
        return not self._reflex_pending.is_set()

    def _maybe_reflex(self, _sim) -> None:
        if not self._reflex_pending.is_set():
            return
        from franky_sim.franka_robot_protocol import MoveStatus, RobotCommand
        from franky_sim.franka_server import BaseCommand

        rs = self._server.robot_servers[0]
        mid = rs.current_motion_id
        if mid == 0:
            return  # no motion to abort yet: wait for one
        rs.stop_motion(send_preemption_signal=False)
        BaseCommand.send_response(rs._tcp_socket, RobotCommand.kMove, mid, MoveStatus.kReflexAborted)
        rs.reset_current_motion_id()
        self._reflex_pending.clear()

    def __enter__(self) -> EmbeddedFrankySim:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
