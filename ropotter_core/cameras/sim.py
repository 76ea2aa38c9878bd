"""The simulated cell's cameras as a ``CameraSource``: ``frames(t)`` advances the cell to ``t``.

The console's control loop steps its ``Cell`` itself and reads ``CellTick.frames``; this adapter is
for code that only wants frames over time (calibration, tests comparing against the RealSense path),
so a cell that nobody else steps still turns its wheel.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ropotter_core.types import CameraFrame


class SimCellCameras:
    """Frames of the selected cameras of a simulated ``Cell`` (a default one when None)."""

    def __init__(self, cell=None, camera_ids: Sequence[str] | None = None) -> None:
        from ropotter_core.cell import Cell, CellConfig

        self.cell = cell if cell is not None else Cell(CellConfig())
        have = [c.camera_id for c in self.cell.config.cameras]
        if camera_ids:
            unknown = [c for c in camera_ids if c not in have]
            if unknown:
                raise ValueError(f"simulated cameras {unknown} do not exist (the cell has {have})")
        self.camera_ids = list(camera_ids) if camera_ids else have

    def frames(self, t: float) -> list[CameraFrame]:
        """The frames due in (cell.t, t], advancing the cell; [] when ``t`` is not after the cell's time."""
        if not np.isfinite(t):
            raise ValueError(f"time must be finite, got {t}")
        if t <= self.cell.t + 1e-12:
            return []
        tick = self.cell.step(t - self.cell.t)
        return [f for f in tick.frames if f.camera_id in self.camera_ids]

    def true_poses(self) -> dict[str, np.ndarray]:
        """Each camera's true T_W_C (what calibration should recover)."""
        return {
            c.camera_id: c.T_W_C.copy() for c in self.cell.config.cameras if c.camera_id in self.camera_ids
        }
