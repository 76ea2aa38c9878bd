"""`ropotter checkpoint`: what a policy checkpoint holds (`info`), and int8 weights for an existing
policy.pt (`int8`, the same as `ropotter train --export-int8` would have written)."""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", choices=("info", "int8"), help="info: print its settings; int8: quantise its weights")
    p.add_argument("path", help="policy.pt, or a `ropotter train --out` folder")
    p.add_argument("--out", default=None, help="int8: where to write (may be PATH itself, replacing it)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    from app.cli import print_result
    from ropotter_core.policy.checkpoint import (
        checkpoint_info,
        int8_checkpoint,
        load_checkpoint,
        policy_file,
        save_checkpoint,
    )

    ck = load_checkpoint(args.path)
    if args.action == "int8":
        if args.out is None:
            raise ValueError("checkpoint int8: give --out (PATH itself to replace it)")
        out = policy_file(args.out)
        save_checkpoint(out, int8_checkpoint(ck))
        ck, args.path = load_checkpoint(out), out
    print_result(checkpoint_info(ck, args.path), args.json)
    return 0
