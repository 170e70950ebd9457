"""Pour-scene throughput: body-steps per second and a per-phase time split (issue 2 benchmark).

    python benchmarks/bench_pour.py --device cuda:0 --sizes 1e3 1e4 1e5 1e6 --out bench_pour.json

Each size: mixed dilated polyhedra (cubes, hexagonal prisms, hulls) packed on a lattice just apart
from contact in an open box, settled for `--warmup` steps so that the contact network is realistic,
then timed. Reported per size (medians of `--repeats`):
- step_graph: a block of steps captured in one CUDA graph (on CPU: direct launches), list
  rebuilds included as they fall due (device-side decision);
- step_direct: the same steps launched one by one from Python (the baseline of this run);
- phase split, each phase launched alone in a loop and synchronised: pair-list rebuild, contact
  forces, integration, bookkeeping (force zeroing and the rebuild check).
Results go to stdout as a table and to JSON with the device, sizes and settings.
"""
from __future__ import annotations

import argparse
import json
import math
import platform
import time

import numpy as np
import warp as wp

from dpdem_warp import shapes
from dpdem_warp.builder import ModelBuilder
from dpdem_warp.generators import pour
from dpdem_warp.kernels.broad_phase import rebuild_due
from dpdem_warp.kernels.integration import integrate_bodies
from dpdem_warp.materials import Material
from dpdem_warp.simulator import Simulator


def build(n: int, device: str, seed: int = 0):
    b = ModelBuilder()
    ice = b.add_material(Material("ice", 917.0, 1e8, 0.3, friction=0.3, restitution=0.3))
    kinds = [shapes.box((0.1, 0.1, 0.1), 0.01), shapes.regular_prism(6, 0.06, 0.08, 0.01),
             shapes.convex_hull(np.random.default_rng(3).normal(0, 0.03, (10, 3)), 0.006)]
    spacing = 2.02 * max(k.bounding_radius for k in kinds)  # bounding spheres just apart: dense from the start
    layers = max(1, round((n / 1e4) ** (1 / 3) * 4))  # deeper piles for larger sizes
    per_layer = math.ceil(n / layers)
    side = math.ceil(math.sqrt(per_layer)) * spacing + 0.2
    lz = layers * spacing + 0.5
    t = 0.2
    for size, at in [((side + 2 * t, side + 2 * t, t), (0, 0, -t / 2)), ((t, side + 2 * t, lz), (-(side + t) / 2, 0, lz / 2)),
                     ((t, side + 2 * t, lz), ((side + t) / 2, 0, lz / 2)), ((side, t, lz), (0, -(side + t) / 2, lz / 2)),
                     ((side, t, lz), (0, (side + t) / 2, lz / 2))]:
        b.add_body(shapes.box(size, 0.01), ice, position=at, kind="fixed")
    pour(b, kinds, ice, n, (side, side, lz), spacing=spacing, base_height=0.02, speed=0.1, seed=seed)
    return b.finalize(device)


def timed(fn, repeats: int, device: str) -> float:
    """Median wall time of fn() [s], synchronised."""
    out = []
    for _ in range(repeats):
        wp.synchronize_device(device)
        t0 = time.perf_counter()
        fn()
        wp.synchronize_device(device)
        out.append(time.perf_counter() - t0)
    return float(np.median(out))


def bench_size(n: int, device: str, block: int, warmup: int, repeats: int) -> dict:
    t0 = time.perf_counter()
    model, state = build(n, device)
    sim = Simulator(model, state, reference_speed=2.0, block_steps=block)
    setup = time.perf_counter() - t0
    sim.run(warmup)  # settle into contact; compiles kernels and captures the graph
    c = sim.collision
    res = dict(bodies=model.n_bodies, setup_s=setup, dt=sim.dt, block_steps=sim.block_steps,
               pairs=int(c.pairs.count.numpy().sum()), grid_dims=c.grid_dims, max_pairs_per_body=c.M)
    res["step_graph_s"] = timed(sim._run_block, repeats, device) / sim.block_steps
    use_graph = sim.use_graph
    sim.use_graph = False
    res["step_direct_s"] = timed(sim._run_block, max(1, repeats // 2), device) / sim.block_steps
    sim.use_graph = use_graph
    reps = sim.block_steps
    res["phase_rebuild_s"] = timed(lambda: [c.rebuild(state, sim.bodies) for _ in range(reps)], repeats, device) / reps
    res["phase_contact_s"] = timed(lambda: [c.contact(sim.bodies, sim.law) for _ in range(reps)], repeats, device) / reps

    def integrate():
        for _ in range(reps):
            wp.launch(integrate_bodies, model.n_bodies, [sim.bodies, model.inertia, sim.gravity, sim.dt,
                                                         sim.step_counter, c.errors], device=device)
    res["phase_integrate_s"] = timed(integrate, repeats, device) / reps

    def bookkeeping():
        for _ in range(reps):
            state.f.zero_()
            state.t.zero_()
            wp.launch(rebuild_due, 1, [c.steps_since, 10**9, c.cond], device=device)
    res["phase_bookkeeping_s"] = timed(bookkeeping, repeats, device) / reps
    sim.check()
    res["body_steps_per_s"] = model.n_bodies / res["step_graph_s"]
    res["steps_per_s"] = 1.0 / res["step_graph_s"]
    res["graph_speedup_vs_direct"] = res["step_direct_s"] / res["step_graph_s"]
    res["rebuilds_per_step"] = 1.0 / c.interval
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--sizes", nargs="+", type=float, default=[1e3, 1e4])
    ap.add_argument("--block", type=int, default=50, help="steps per captured graph")
    ap.add_argument("--warmup", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default="bench_pour.json")
    args = ap.parse_args()
    wp.init()
    dev = wp.get_device(args.device)
    info = dict(device=args.device, device_name=dev.name, warp=wp.__version__, host=platform.node(),
                block=args.block, warmup=args.warmup, repeats=args.repeats, precision="float64",
                date=time.strftime("%Y-%m-%d %H:%M:%S"))
    rows = []
    for n in args.sizes:
        r = bench_size(int(n), args.device, args.block, args.warmup, args.repeats)
        rows.append(r)
        with open(args.out, "w") as f:  # rewritten after every size: a crash keeps what was measured
            json.dump(dict(info=info, results=rows), f, indent=1)
    print(f"\npour benchmark on {dev.name} ({args.device}), Warp {wp.__version__}, float64, medians of {args.repeats}")
    print(f"{'bodies':>9} {'body-steps/s':>13} {'steps/s':>9} {'graph/direct':>12} {'rebuild':>9} {'contact':>9} "
          f"{'integrate':>9} {'other':>9}  (phase times per call, ms)")
    for r in rows:
        print(f"{r['bodies']:>9d} {r['body_steps_per_s']:>13.3e} {r['steps_per_s']:>9.0f} {r['graph_speedup_vs_direct']:>12.2f} "
              f"{1e3 * r['phase_rebuild_s']:>9.3f} {1e3 * r['phase_contact_s']:>9.3f} {1e3 * r['phase_integrate_s']:>9.3f} "
              f"{1e3 * r['phase_bookkeeping_s']:>9.3f}")


if __name__ == "__main__":
    main()
