"""`ropotter eval SUITE`: the paper's evaluations. `mesh` is Table I (ropotter_core.eval.mesh_eval).

Each suite is a sub-subcommand with its own options; `eval policies` (Table II) is added here by
registering a parser in ``SUITES`` with its logic in ``ropotter_core/eval/``.
"""

from __future__ import annotations

import argparse


def _add_mesh(p: argparse.ArgumentParser) -> None:
    p.add_argument("--tasks", default="wide,tall", help="comma-separated bowl tasks (wide, tall)")
    p.add_argument("--masses", default="0.30", help="comma-separated clay masses, kg")
    p.add_argument("--duration", type=float, default=60.0, help="seconds of bowl-making per session")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick", action="store_true", help="one short wide-bowl session (tests, smoke checks)")
    p.add_argument("--sessions", action="store_true", help="also print every session's rows")


def _run_mesh(args: argparse.Namespace) -> dict:
    from ropotter_core.eval.mesh_eval import MeshEvalConfig, evaluate

    try:
        tasks = tuple(t.strip() for t in args.tasks.split(",") if t.strip())
        masses = tuple(float(m) for m in args.masses.split(",") if m.strip())
    except ValueError as e:
        raise ValueError(f"--masses must be numbers in kg: {e}") from e
    if args.quick:
        cfg = MeshEvalConfig(tasks=("wide",), masses_kg=masses[:1], duration=20.0, seed=args.seed)
    else:
        cfg = MeshEvalConfig(tasks=tasks, masses_kg=masses, duration=args.duration, seed=args.seed)
    res = evaluate(cfg)
    out = {"source": res["source"]}
    out.update(res["table"])
    out["meets_targets"] = res["meets_targets"]
    out["ablations_worse"] = res["ablations_worse"]
    if args.sessions:
        out["sessions"] = res["sessions"]
    return out


SUITES = {"mesh": ("RoPotter-Mesh reconstruction ablation (Table I)", _add_mesh, _run_mesh)}


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="suite", metavar="SUITE")
    for name, (help_, add, _) in SUITES.items():
        sp = sub.add_parser(name, help=help_, description=help_)
        sp.add_argument("--json", action="store_true", help="print one JSON object")
        add(sp)


def run(args: argparse.Namespace) -> int:
    from app.cli import print_result

    if not getattr(args, "suite", None):
        raise ValueError(f"choose a suite: {', '.join(SUITES)}")
    print_result(SUITES[args.suite][2](args), args.json)
    return 0
