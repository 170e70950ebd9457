"""How much the planes pass's answer changes from one step to the next in the settled pile: per
step, the edge-family entries it listed (an entry is its pair slot and feature), those not listed
the step before, how many of those touch (a nonzero spring after the force pass), and those
dropped: how stable the filters' answer is, which any scheme that runs them less often than every
step has to cover with a margin (docs/model-notes.md, twenty-ninth and thirtieth sessions). A
count, not a timing: CPU is the default.

    python benchmarks/filter_churn.py --bodies 1e4 --steps 100 --json churn.json
"""
from __future__ import annotations

import argparse
import json
import platform
from pathlib import Path

import numpy as np
import warp as wp

from bench_pour import build
from pile_tile import REFERENCE_SPEED
from dpdem_warp.simulator import Simulator

KEY = 1 << 32  # slot * KEY + feature: one integer per entry


def edge_entries(collision) -> dict[int, bool]:
    """The last contact pass's edge-family entries: key -> whether it touched (nonzero spring)."""
    h = collision.hist[collision.parity]
    lo, hi = h.v_cap, h.v_cap + int(h.used.numpy()[1])
    keys = h.slot.numpy()[lo:hi].astype(np.int64) * KEY + h.feature.numpy()[lo:hi].astype(np.int64)
    touching = np.linalg.norm(h.slip.numpy()[lo:hi], axis=1) > 0.0
    return dict(zip(keys.tolist(), touching.tolist()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bodies", type=float, default=1e3)
    ap.add_argument("--warmup", type=int, default=30, help="steps before counting")
    ap.add_argument("--steps", type=int, default=40, help="steps counted")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    wp.config.quiet = True
    model, state = build(int(args.bodies), args.device)
    sim = Simulator(model, state, reference_speed=REFERENCE_SPEED)
    sim.run(args.warmup)
    c = sim.collision
    lists0, rebuilds0 = int(c.lists_made.numpy()[0]), c.n_rebuilds
    before = edge_entries(c)
    rows = []
    for _ in range(args.steps):
        sim.run(1)
        now = edge_entries(c)
        new = [k for k in now if k not in before]
        rows.append(dict(entries=len(now), new=len(new), new_touching=sum(now[k] for k in new),
                         dropped=sum(k not in now for k in before), touching=sum(now.values())))
        before = now
    speed = float(np.linalg.norm(state.v.numpy(), axis=1).max())
    cols = list(rows[0])
    table = np.array([[r[k] for k in cols] for r in rows])
    out = dict(device=str(wp.get_device(args.device)), host=platform.node(), bodies=model.n_bodies, dt=sim.dt,
               warmup=args.warmup, steps=args.steps, listings=int(c.lists_made.numpy()[0]) - lists0,
               rebuilds=c.n_rebuilds - rebuilds0, max_speed=speed, median={k: float(v) for k, v in
                                                                         zip(cols, np.median(table, axis=0))},
               most={k: int(v) for k, v in zip(cols, table.max(axis=0))},
               total_new_touching=int(table[:, cols.index("new_touching")].sum()), per_step=rows)
    print(f"{model.n_bodies} bodies on {out['device']}, dt {sim.dt:.3g} s, {args.steps} steps after {args.warmup} "
          f"({out['listings']} listings, {out['rebuilds']} rebuilds), largest speed {speed:.3g} m/s")
    print(f"{'per step':10s}" + "".join(f"{k:>14s}" for k in cols))
    for label in ("median", "most"):
        print(f"{label:10s}" + "".join(f"{out[label][k]:14.0f}" for k in cols))
    print(f"new entries that touch, all steps: {out['total_new_touching']}")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
