"""The console's RoPotter-Mesh tracker: session.MeshTracker fed the observation's dense cross-section.

session.MeshTracker slices ``obs.points`` (the sparse 1,024-point merged cloud), which leaves too few
slab points near the wheel for M0 ("mesh has no wheel-attached bottom row"). The observation already
carries the section cut from the revolution's dense cloud (``cross_section`` + ``cross_section_mask``):
this subclass feeds that to the estimator and keeps MeshTracker's way of attaching the vertices
(boundary loop first), so the recorder and a mesh-encoder policy see the same fields as in a session.
Drop it once MeshTracker slices the cross-section itself.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from ropotter_core.session import MeshTracker
from ropotter_core.types import Observation


def section_slab(obs: Observation) -> np.ndarray:
    """(M, 2) (x, z) section points of an observation: the masked dense cross-section when present,
    else the slab of the merged cloud."""
    if obs.cross_section is not None and obs.cross_section_mask is not None:
        cs = np.asarray(obs.cross_section, dtype=float)[np.asarray(obs.cross_section_mask, bool)]
        if len(cs):
            return cs
    from ropotter_core.perception import slab_points

    return slab_points(obs.points)[0]


def attach_mesh(obs: Observation, est: Any) -> Observation:
    """The estimate's vertices/faces on the observation, boundary loop first (as MeshTracker does)."""
    n = len(est.vertices)
    order = np.concatenate([est.boundary, np.setdiff1d(np.arange(n), est.boundary)])
    inv = np.empty(n, dtype=np.int64)
    inv[order] = np.arange(n)
    flags = obs.flags + (() if est.ok else ("mesh_failed",))
    return dataclasses.replace(obs, mesh_vertices=est.vertices[order], mesh_faces=inv[est.faces], flags=flags)


class SectionMeshTracker(MeshTracker):
    """MeshTracker on the dense cross-section (see the module docstring)."""

    def update(self, obs: Observation) -> tuple[Observation, Any]:
        from ropotter_core.estimator.estimator import MeshEstimator

        slab = section_slab(obs)
        est = None
        if self.estimator is None:
            try:
                self.estimator = MeshEstimator(slab, finger=self.finger, t=obs.t)
                est = self.estimator.estimate
            except ValueError as e:  # too few section points yet: try at the next revolution
                self.last_error = str(e)
        else:
            est = self.estimator.step(slab, obs.finger_pose, obs.t)
        if est is None:
            return obs, None
        return attach_mesh(obs, est), est
