"""The console's RoPotter-Mesh tracker: session.MeshTracker fed the observation's dense cross-section.

session.MeshTracker slices ``obs.points`` (the sparse 1,024-point merged cloud), which leaves too few
slab points near the wheel for M0 ("mesh has no wheel-attached bottom row"). The observation already
carries the section cut from the revolution's dense cloud (``cross_section`` + ``cross_section_mask``):
this subclass feeds that to the estimator and keeps MeshTracker's way of attaching the vertices
(boundary loop first: only ``slab`` is overridden), so the recorder and a mesh-encoder policy see the same fields as in a session.
Drop it once MeshTracker slices the cross-section itself.
"""

from __future__ import annotations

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


class SectionMeshTracker(MeshTracker):
    """MeshTracker on the dense cross-section (see the module docstring)."""

    def slab(self, obs: Observation) -> np.ndarray:
        return section_slab(obs)
