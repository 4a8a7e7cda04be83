"""Console script ``torchcontact``."""
from __future__ import annotations

import argparse
import sys


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="torchcontact", description="Contact-rich planning in PyTorch")
    sub = p.add_subparsers(dest="cmd", required=True)
    d = sub.add_parser("demo", help="batched MPPI pushes a box to several goals and prints the result")
    d.add_argument("--samples", type=int, default=512)
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--device", default="cpu")
    args = p.parse_args(argv)
    if args.cmd == "demo":
        from .demo import main as demo

        return demo(args.samples, args.seed, args.device)
    return 2


if __name__ == "__main__":
    sys.exit(main())
