"""Which tensors of two checkpoints differ: names only in one, and of the shared ones those not equal, with
the largest absolute difference of each.

    .venv/bin/python tools/checkpoint_diff.py A.pt B.pt [--prefix-out refiner.]

--prefix-out leaves out the tensors under a module (e.g. the refiner a stage added on top of B).
"""
from __future__ import annotations

import argparse
import sys

import torch

from ivf.models.checkpoint import read_checkpoint


def differences(a: dict, b: dict, skip: tuple[str, ...] = ()) -> tuple[list[str], list[str], dict[str, float]]:
    """(names only in a, names only in b, {shared name: max |a - b|} for those not equal)."""
    a = {k: v for k, v in a.items() if not k.startswith(skip)}
    b = {k: v for k, v in b.items() if not k.startswith(skip)}
    changed = {k: float((a[k].double() - b[k].double()).abs().max()) for k in a.keys() & b.keys()
               if not torch.equal(a[k], b[k].to(a[k].dtype))}
    return sorted(a.keys() - b.keys()), sorted(b.keys() - a.keys()), changed


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--prefix-out", action="append", default=[], help="leave out names starting with this")
    args = ap.parse_args()
    only_a, only_b, changed = differences(read_checkpoint(args.a).state_dict, read_checkpoint(args.b).state_dict,
                                          tuple(args.prefix_out))
    print(f"only in A: {len(only_a)}; only in B: {len(only_b)}; shared and different: {len(changed)}")
    for name in sorted(changed):
        print(f"  {name}: max |A - B| {changed[name]:.6g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
