"""`ropotter replay SESSION [--episode K] [--policy CKPT] --json`: headless replay, per-stream differences."""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("session", help="a recorded zarr episode store")
    p.add_argument("--episode", type=int, default=None, help="episode index (default: all)")
    p.add_argument("--policy", default=None, help="a policy checkpoint to run on every replayed observation")
    p.add_argument("--no-estimator", action="store_true", help="perception only")
    p.add_argument("--json", action="store_true")


def run(args: argparse.Namespace) -> int:
    from app.cli import print_result
    from ropotter_core.data.replay import replay_episode
    from ropotter_core.data.store import EpisodeStore

    store = EpisodeStore.open(args.session, "r")
    policy = None
    if args.policy:
        from ropotter_core.policy.inference import DiffusionPolicy

        policy = DiffusionPolicy.from_checkpoint(args.policy, seed=0)
    eps = [args.episode] if args.episode is not None else list(range(store.n_episodes))
    if not eps:
        raise ValueError(f"{args.session} holds no episodes")
    reports = [replay_episode(store, k, policy=policy, estimator=not args.no_estimator, progress=not args.json)
               for k in eps]
    res = reports[0].as_dict() if len(reports) == 1 else {
        "episodes": [r.as_dict() for r in reports],
        "identical": all(r.identical for r in reports),
        "realtime_factor": sum(r.session_s for r in reports) / max(sum(r.wall_s for r in reports), 1e-9),
    }
    print_result(res, args.json)
    return 0 if all(r.identical for r in reports) else 1
