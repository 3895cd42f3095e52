"""`python -m helsa_torchrl.export SRC DST`: a checkpoint's policy file (`checkpoint.export_policy`).

The policy file keeps what inference needs (the policy networks, the config, the counters, the
recorded command and commit) and drops optimizers, replay buffers and RNG states, e.g. to package a
run's result; `load_helsa_policy` and `python -m helsa_torchrl.evaluate checkpoint=DST` load it.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from .checkpoints import checkpoint_info, export_policy

__all__ = ["main"]


def main(argv: Sequence[str] | None = None) -> None:
    """Parse SRC DST, write the policy file, print both sizes; a bad SRC exits 2 with its message."""
    parser = argparse.ArgumentParser(
        prog="python -m helsa_torchrl.export", description=__doc__.split("\n")[0]
    )
    parser.add_argument("src", help="a training checkpoint (e.g. runs/NAME/TIME/last.pt)")
    parser.add_argument("dst", help="the policy file to write (e.g. policy.pt)")
    args = parser.parse_args(argv)
    try:
        before = checkpoint_info(args.src)["size_bytes"]
        dst = export_policy(args.src, args.dst)
    except ValueError as err:
        print(f"helsa_torchrl.export: {err}", file=sys.stderr)
        sys.exit(2)
    after = checkpoint_info(dst)
    print(
        f"{dst}: {after['size_bytes'] / 1e6:.2f} MB (from {before / 1e6:.2f} MB), command: {after['command']}"
    )


if __name__ == "__main__":
    main()
