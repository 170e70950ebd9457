"""Direct (ungraphed) steps of the settled pile, to run under Nsight Compute (ncu), which then
sees each kernel launch on its own. `--lineinfo` compiles the kernels with line information.

    ncu --clock-control none -k regex:'vertex_contact_forces|edge_contact_forces' \\
        --launch-skip 80 --launch-count 2 --section SourceCounters -o prof \\
        python benchmarks/profile_steps.py --bodies 1e4
    ncu -i prof.ncu-rep --page source --csv --print-source sass > sass.csv
    python benchmarks/sass_summary.py sass.csv --json sass.json

(--launch-skip 80: past the first 40 steps' launches of the two kernels; 80 steps run in all.)
benchmarks/ncu_step.sh runs this for the five per-step kernels with the warp-state samples.
"""
from __future__ import annotations

import argparse

import warp as wp

from bench_pour import build
from pile_tile import REFERENCE_SPEED
from dpdem_warp.simulator import Simulator


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bodies", type=float, default=1e4)
    ap.add_argument("--steps", type=int, default=80)
    ap.add_argument("--device", default="cuda:0")
    ap.add_argument("--lineinfo", action="store_true", help="compile the kernels with line information")
    args = ap.parse_args()
    wp.config.lineinfo = args.lineinfo
    model, state = build(int(args.bodies), args.device)
    sim = Simulator(model, state, reference_speed=REFERENCE_SPEED, use_graph=False)
    for _ in range(args.steps):
        sim.step()
    wp.synchronize_device(args.device)
    sim.check()
    print(f"{args.steps} direct steps of the {model.n_bodies}-body pile on {args.device}")


if __name__ == "__main__":
    main()
