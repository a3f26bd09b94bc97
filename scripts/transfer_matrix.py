"""The transfer matrix: UniAda made on each victim, injected into every other, in closed loop.

    python scripts/transfer_matrix.py --victim highway-pilotnet,highway-pilotnet-plain,highway-pilotnet-uat,highway-cilrs \
        --eps 4 --episodes 10 --out runs/transfer

Writes transfer.md and transfer.json into --out (one resumable folder per target); see
uniada_sim/bench/transfer.py.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--victim", required=True, help="comma list of victim specs that take the same frames")
    p.add_argument("--scenario", default=None, help="scenario (default: the first victim's own)")
    p.add_argument("--eps", type=float, default=4.0, help="L-inf bound [pixel levels out of 255] (default: 4)")
    p.add_argument("--episodes", type=int, default=10, help="paired episodes per cell (default: 10)")
    p.add_argument("--seed", type=int, default=410_000, help="first episode seed (default: 410000)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    p.add_argument("--backend", default="process", choices=("process", "ray", "serial"))
    p.add_argument("--out", type=Path, default=Path("runs/transfer"))
    args = p.parse_args(argv)
    from uniada_sim.errors import UserError
    from uniada_sim.bench.transfer import transfer_matrix
    from uniada_sim.workers import Pool
    from uniada_sim.victims import load_victim

    try:
        if not 0 < args.eps <= 255 or args.episodes < 1:
            raise UserError(f"--eps {args.eps:g} / --episodes {args.episodes}: expected eps in (0, 255], episodes >= 1")
        victims = [load_victim(s.strip()) for s in args.victim.split(",") if s.strip()]
        if len(victims) < 2:
            raise UserError(f"--victim {args.victim!r}: expected at least two victims")
        scenario = args.scenario or victims[0].scenario
        transfer_matrix(victims, scenario, args.eps, args.episodes, args.seed, args.out,
                        pool=Pool(args.backend, args.workers))
    except UserError as err:
        sys.exit(f"transfer_matrix: {err}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
