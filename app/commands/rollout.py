"""`ropotter rollout`: roll a trained policy out in the simulated cell and score the bowl."""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--policy", required=True, help="checkpoint (OUT/policy.pt from `ropotter train`)")
    p.add_argument("--task", choices=("wide", "tall"), default="wide")
    p.add_argument("--mass", type=float, default=250.0, help="clay mass, g")
    p.add_argument("--seconds", type=float, default=60.0, help="cell time to run, s")
    p.add_argument(
        "--demos", default=None, help="demonstration store for BCD (default: the checkpoint's dataset)"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--budget-ms", type=float, default=40.0, help="inference budget per chunk, ms")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--json", action="store_true")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from ropotter_core.policy.threads import prefer_passive_openmp

    prefer_passive_openmp()
    import torch

    from app.cli import print_result
    from ropotter_core.policy.checkpoint import load_checkpoint
    from ropotter_core.policy.inference import DiffusionPolicy
    from ropotter_core.policy.rollout import RolloutConfig, demonstrated_bowls, run_rollout

    torch.set_num_threads(2)
    cfg = RolloutConfig(
        task=args.task,
        mass_kg=args.mass / 1e3,
        seconds=args.seconds,
        budget_ms=args.budget_ms,
        seed=args.seed,
    )
    ckpt = load_checkpoint(args.policy)
    policy = DiffusionPolicy.from_checkpoint(args.policy, device=args.device, seed=args.seed)
    demos_path = args.demos or ckpt.get("dataset_path")
    demos = demonstrated_bowls(demos_path) if demos_path and Path(demos_path).exists() else None
    report = run_rollout(
        policy, cfg, demos=demos, needs_mesh=policy.encoder == "mesh", progress=not args.no_progress
    )
    out = {
        "policy": str(args.policy),
        "encoder": policy.encoder,
        "demos": demos_path if demos else None,
        **report.summary(),
    }
    print_result(out, args.json)
    return 0
