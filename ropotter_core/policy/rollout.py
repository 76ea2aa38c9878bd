"""Closed-loop rollout of a trained policy in the simulated cell, headless, on the virtual clock.

One tick is ``ropotter_core.session.Session``'s (the composition the demonstrations are recorded with):
control loop (chunk target due now -> safety -> arm -> clay step -> camera frames) -> perception (a
merged observation once per revolution) -> [RoPotter-Mesh step, vertices attached] -> policy. The chunk is handed to the loop only at the first tick after
planning time + the measured inference time, as the console's worker thread would deliver it, so
late inference shows up as dropped stale actions and is counted as over budget, not hidden by the
virtual clock. The result scores the final bowl: outer diameter and height of the simulated clay,
and the BCD of the last perceived cloud to the demonstrated bowls' last perceived clouds.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ropotter_core.data import schema
from ropotter_core.session import BOWL_GOALS as TASKS  # the paper's goal bowls: (outer diameter, height), m
from ropotter_core.types import ActionChunk, Observation, Policy


@dataclass(frozen=True)
class RolloutConfig:
    task: str = "wide"
    mass_kg: float = 0.25
    seconds: float = 60.0
    budget_ms: float = 1000.0 / schema.CONTROL_HZ  # one control tick
    seed: int = 0

    def __post_init__(self) -> None:
        if self.task not in TASKS:
            raise ValueError(f"task must be one of {sorted(TASKS)}, got {self.task!r}")
        if not (np.isfinite(self.mass_kg) and 0.05 <= self.mass_kg <= 1.0):
            raise ValueError(f"mass_kg must be within 0.05..1.0 kg, got {self.mass_kg}")
        if not (np.isfinite(self.seconds) and self.seconds > 0):
            raise ValueError(f"seconds must be positive, got {self.seconds}")
        if not (np.isfinite(self.budget_ms) and self.budget_ms > 0):
            raise ValueError(f"budget_ms must be positive, got {self.budget_ms}")


@dataclass(frozen=True)
class RolloutReport:
    """What the bowl came out like and how the loop behaved (mm only here, in the report)."""

    task: str
    mass_kg: float
    seconds: float
    outer_diameter_mm: float
    height_mm: float
    wall_thickness_mm: float
    goal_diameter_mm: float
    goal_height_mm: float
    bcd_mm_mean: float | None  # to the demonstrated bowls (None without demos)
    bcd_mm_min: float | None
    n_demos: int
    observations: int
    chunks: int
    over_budget: int
    stale_actions_dropped: int
    inference_ms_median: float | None
    inference_ms_max: float | None
    overruns: int
    safety_notes: dict[str, int] = field(default_factory=dict)
    final_points: np.ndarray | None = None

    def summary(self) -> dict:
        d = dataclasses.asdict(self)
        d.pop("final_points")
        return d


def demo_duration_s(path: str | Path) -> float | None:
    """The longest demonstrated episode (s), from the store's episode metadata; None when unknown."""
    import zarr

    eps = zarr.open_group(str(path), mode="r").attrs.get("episodes", [])
    d = [float(e["duration_s"]) for e in eps if isinstance(e, dict) and e.get("duration_s")]
    return max(d) if d else None


def demonstrated_bowls(path: str | Path) -> list[np.ndarray]:
    """The last perceived cloud of every episode in a demonstration store (the demonstrated bowls)."""
    import zarr

    root = zarr.open_group(str(path), mode="r")
    for k in ("data/point_cloud", "data/obs_fresh", "meta/episode_ends"):
        if k not in root:
            raise ValueError(f"demonstrations {path} are missing {k}")
    fresh = np.asarray(root["data/obs_fresh"][:], bool)
    ends = np.asarray(root["meta/episode_ends"][:], np.int64)
    starts = np.concatenate([[0], ends[:-1]])
    rows = []
    for s, e in zip(starts, ends, strict=True):
        f = np.flatnonzero(fresh[s:e])
        if f.size:
            rows.append(s + f[-1])
    if not rows:
        raise ValueError(f"demonstrations {path} have no observations")
    return [np.asarray(c, float) for c in root["data/point_cloud"].oindex[np.array(rows)]]


def run_rollout(
    policy: Policy,
    cfg: RolloutConfig,
    demos: list[np.ndarray] | None = None,
    needs_mesh: bool = False,
    progress: bool = True,
) -> RolloutReport:
    """Roll ``policy`` out for ``cfg.seconds`` of cell time in the headless ``Session`` the demonstrations
    were recorded with (same start pose, arm limits, cameras, perception and mesh record order)."""
    from tqdm import tqdm

    from ropotter_core.eval.chamfer import bcd_mm
    from ropotter_core.session import Session, SessionConfig

    session = Session(SessionConfig(task=cfg.task, mass_kg=cfg.mass_kg, seed=cfg.seed, estimator=needs_mesh))
    if hasattr(policy, "reset"):
        policy.reset()
    pending: list[tuple[float, ActionChunk]] = []
    inf_ms: list[float] = []
    over = [0]
    last_obs: list[Observation] = []

    def plan(obs: Observation) -> None:  # re-plan on every new observation
        if needs_mesh and obs.mesh_vertices is None:
            return  # RoPotter-Mesh not initialised yet (first turn): hold, as the console does
        rec = session.loop.last_record
        chunk = policy.act(obs, rec.state.finger_pose, rec.t_actual)
        inf_ms.append(chunk.inference_ms)
        if chunk.inference_ms > cfg.budget_ms:
            over[0] += 1
        pending[:] = [(rec.t_actual + chunk.inference_ms / 1e3, chunk)]
        last_obs[:] = [obs]

    session.on_observation.append(plan)
    notes: dict[str, int] = {}
    n_ticks = max(1, round(cfg.seconds * schema.CONTROL_HZ))
    desc = f"rollout {cfg.task} {cfg.mass_kg * 1e3:.0f} g"
    for _ in tqdm(range(n_ticks), desc=desc, unit="tick", disable=not progress):
        session.loop.clock.sleep_until(session.loop.next_due())
        if pending and session.loop.now >= pending[0][0]:
            session.loop.submit_chunk(pending.pop()[1])  # delivered when inference would have finished
        st = session.tick()
        for r in st.record.reasons:  # counted by kind: "step limited # -> # mm"
            key = re.sub(r"\d+(\.\d+)?", "#", r)
            notes[key] = notes.get(key, 0) + 1
    od_gt, h_gt = session.ground_truth()
    final = last_obs[0] if last_obs else session.last_observation
    bcds = [bcd_mm(final.points, d) for d in demos] if (demos and final is not None) else []
    stats = session.loop.stats()
    od, h = TASKS[cfg.task]
    return RolloutReport(
        task=cfg.task,
        mass_kg=cfg.mass_kg,
        seconds=cfg.seconds,
        outer_diameter_mm=od_gt * 1e3,
        height_mm=h_gt * 1e3,
        wall_thickness_mm=float(session.cell.clay_state().wall_thickness) * 1e3,
        goal_diameter_mm=od * 1e3,
        goal_height_mm=h * 1e3,
        bcd_mm_mean=float(np.mean(bcds)) if bcds else None,
        bcd_mm_min=float(np.min(bcds)) if bcds else None,
        n_demos=len(demos or []),
        observations=session.observations,
        chunks=len(inf_ms),
        over_budget=over[0],
        stale_actions_dropped=int(stats.stale_actions_dropped),
        inference_ms_median=float(np.median(inf_ms)) if inf_ms else None,
        inference_ms_max=float(np.max(inf_ms)) if inf_ms else None,
        overruns=int(stats.overruns),
        safety_notes=notes,
        final_points=None if final is None else final.points,
    )
