"""Bonded-sheet throughput: element-steps/s and bond-point-steps/s of the full step (contacts,
bonds with tension + shear failure, damping and the breakage log, integration), with a per-phase
split and two baselines measured in the same run:
  * the bond phase alone (its kernel launched back to back, no contacts, no integration);
  * the same sheet with elements and bonds stored in RANDOM order instead of Morton order.

Scene: a level-ice hex sheet (1 m cells, 0.5 m thick, r = 2 cm, E = 5 GPa, σ_t = 0.6 MPa,
`moment` placement, ζ = 0.1), no gravity, all bodies given small random velocities (so damping
and contact see motion); a fraction of the bonds (default 5%) is broken before the run, so that
those pairs go through the contact kernel ("contacts of broken pieces switched on").

    python benchmarks/bench_bonded_sheet.py                      # 1e4 on the CPU
    python benchmarks/bench_bonded_sheet.py 1e4 1e5 1e6 --device cuda:0 --json out.json

Steps are run in blocks captured as graphs (Simulator.run with use_graph; on the CPU the
experimental CPU graphs are used too, --no-graph to switch off), the breakage log is drained
after every block (its cost is in the timing).
"""
from __future__ import annotations

import argparse
import json
import os
import math
import platform
import sys
import time

import numpy as np
import warp as wp

from cuda_timing import kernel_times
from dpdem_warp.bonds import BondMaterial, BondSet
from dpdem_warp.builder import ModelBuilder
from dpdem_warp.ice_sheet import add_sheet
from dpdem_warp.kernels.bond import DEFAULT_PRECISION, PRECISIONS
from dpdem_warp.materials import Material
from dpdem_warp.sheet import hex_sheet, square_sheet
from dpdem_warp.simulator import Simulator


_HOST = {}  # the last host-side sheet built in this process: (n, mesh, order, placement, seed) -> parts


def build(n: int, device: str, mesh: str, order: str, placement: str, broken: float, seed: int = 0,
          precision: str = DEFAULT_PRECISION):
    """The sheet on the device, with `broken` of its bonds broken and small random velocities.
    The host-side part (tessellation, elements, bonds: most of the build time at 1e6) of the last
    sheet is kept, so that the runs of that sheet in other precisions, which follow it, reuse it."""
    key = (n, mesh, order, placement, seed)
    reused = key in _HOST
    if not reused:
        _HOST.clear()  # one sheet at a time: earlier sizes need not stay in memory
        _HOST[key] = build_host(n, mesh, order, placement, seed)
    b, bonds, host_s = _HOST[key]
    t0 = time.perf_counter()
    model, state = b.finalize(device)
    phase = bonds.finalize(model, precision=precision)
    rng = np.random.default_rng(seed + 1)
    if broken > 0:
        gone = rng.random(bonds.n_bonds) < broken
        mask = phase.arrays.mask.numpy()
        mask[: bonds.n_bonds][gone] = 0
        intact = phase.arrays.intact.numpy()
        intact[: bonds.n_bonds][gone] = 0
        phase.arrays.mask.assign(mask)
        phase.arrays.intact.assign(intact)
    state.v.assign(rng.normal(0.0, 1e-3, (model.n_bodies, 3)))
    t_fin = time.perf_counter() - t0
    return dict(model=model, state=state, phase=phase, bonds=bonds,
                build_s=dict(host_s, finalize=t_fin, host_reused=reused))


def build_host(n: int, mesh: str, order: str, placement: str, seed: int):
    """ModelBuilder and BondSet of the sheet, and their build times [s]."""
    t0 = time.perf_counter()
    side = math.sqrt(n)
    if mesh == "hex":
        tess = hex_sheet(side, side * math.sqrt(3.0) / 2.0, 0.5, 1.0, z_bottom=-0.25)
    else:
        tess = square_sheet(side, side, 0.5, 1.0, z_bottom=-0.25)
    t_tess = time.perf_counter() - t0
    b = ModelBuilder(gravity=(0.0, 0.0, 0.0))
    m = b.add_material(Material("ice", 900.0, 5e9, 0.3, friction=0.3, restitution=0.5))
    t0 = time.perf_counter()
    els = add_sheet(b, tess, 0.02, m, spatial_order=(order == "morton"),
                    cell_order=None if order == "morton" else np.random.default_rng(seed).permutation(len(tess.cells)))
    t_el = time.perf_counter() - t0
    t0 = time.perf_counter()
    mat = BondMaterial(young=5e9, poisson=0.3, sigma_t=0.6e6, cohesion=0.6e6, friction_angle_deg=30.0,
                       damping_ratio=0.1)
    bonds = BondSet.from_sheet(b, tess, els.body_ids, mat, placement)
    t_b = time.perf_counter() - t0
    return b, bonds, dict(tessellation=t_tess, elements=t_el, bonds=t_b)


def timed(fn, n_rep: int, device) -> float:
    wp.synchronize_device(device)
    t0 = time.perf_counter()
    for _ in range(n_rep):
        fn()
    wp.synchronize_device(device)
    return (time.perf_counter() - t0) / n_rep


def graph_of(fn, steps: int, device):
    """Capture `steps` calls of fn in one graph; returns a replay function."""
    with wp.ScopedCapture(device=device) as cap:
        for _ in range(steps):
            fn()
    g = cap.graph
    return lambda: wp.capture_launch(g)


def bench_one(n: int, args, order: str, precision: str) -> dict:
    s = build(n, args.device, args.mesh, order, args.placement, args.broken, precision=precision)
    model, state, phase = s["model"], s["state"], s["phase"]
    sim = Simulator(model, state, dt_factor=0.5, phases=[phase], use_graph=args.graph, block_steps=args.block,
                    max_pairs_per_body=args.max_pairs, **({} if args.concurrent else {"concurrent": False}),
                    **({} if args.filter_precision is None else {"filter_precision": args.filter_precision}))
    dev = sim.device
    n_el, n_pts = model.n_bodies, phase.n_points
    # warm-up (compile, first graph capture)
    sim.run(args.block, callback=phase.drain, every=args.block)
    blocks = max(1, int(math.ceil(args.steps / args.block)))
    c = sim.collision
    lists0 = int(c.lists_made.numpy()[0]) if hasattr(c, "lists_made") else 0
    wp.synchronize_device(dev)
    steps0 = sim.steps_done
    t0 = time.perf_counter()
    for _ in range(blocks):
        sim.run(args.block)
        phase.drain()
    wp.synchronize_device(dev)
    # the steps that ran: with graphs (CPU graphs too), run() goes in whole blocks of
    # min(--block, rebuild interval) steps, so run(50) makes 60 at the default interval of 20
    steps = sim.steps_done - steps0
    t_step = (time.perf_counter() - t0) / steps
    out = dict(order=order, precision=precision, elements=n_el, bonds=phase.n_bonds, bond_points=n_pts,
               pre_broken_bonds=int(phase.n_bonds - (phase.arrays.intact.numpy()[: phase.n_bonds] > 0).sum()),
               dt=sim.dt, steps_timed=steps, step_s=t_step, element_steps_per_s=n_el / t_step,
               bond_point_steps_per_s=n_pts / t_step,
               build_s=s["build_s"], broken_during_run=phase.broken_counts())
    if hasattr(c, "lists_made"):  # sub-contact lists made per timed step
        out["lists_per_step"] = (int(c.lists_made.numpy()[0]) - lists0) / steps
    if args.split:
        reps = max(1, blocks)
        k = args.block

        def run_phase(fn):
            if args.graph:
                rep = graph_of(fn, k, dev)
                return timed(rep, reps, dev) / k
            return timed(lambda: [fn() for _ in range(k)], reps, dev) / k

        bodies = sim.bodies
        split = {}
        split["contact"] = run_phase(lambda: sim.collision.contact(bodies, sim.law))
        cuda = wp.get_device(dev).is_cuda
        if cuda:  # the contact phase per kernel (steps that keep their list), from CUDA events [s per step]
            out["contact_kernels_s"] = kernel_times(lambda: c.contact(bodies, sim.law), k)
        if hasattr(c, "list_contacts"):  # making the sub-contact list, per listing (the loops: see bench_pour)
            split["list"] = run_phase(lambda: c.list_contacts(bodies))
            if cuda:
                out["list_kernels_s"] = kernel_times(lambda: c.list_contacts(bodies), k)
            c.list_due.fill_(1)
        split["bonds"] = run_phase(lambda: phase.apply(sim))

        split["integrate"] = run_phase(sim.integrate)  # with the motion check
        split["rebuild_pairs"] = timed(lambda: sim.collision.rebuild(state, bodies), 3, dev)
        out["split_s"] = split
        out["bond_phase_alone"] = dict(step_s=split["bonds"], element_steps_per_s=n_el / split["bonds"],
                                       bond_point_steps_per_s=n_pts / split["bonds"])
    sim.check()
    phase.check()
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("sizes", nargs="*", type=float, default=[1e4], help="element counts (default 1e4)")
    p.add_argument("--device", default=None, help="warp device (default: cuda:0 if present, else cpu)")
    p.add_argument("--mesh", default="hex", choices=["hex", "square"])
    p.add_argument("--placement", default="moment", choices=["moment", "corners"])
    p.add_argument("--precision", nargs="+", default=[DEFAULT_PRECISION], choices=PRECISIONS,
                   help="bond kernel precision(s), each run in turn (BondSet.finalize)")
    p.add_argument("--steps", type=int, default=None, help="timed steps (default 200 CPU, 2000 CUDA)")
    p.add_argument("--block", type=int, default=50, help="steps per captured block (even)")
    p.add_argument("--broken", type=float, default=0.05, help="fraction of bonds broken before the run")
    p.add_argument("--max-pairs", type=int, default=16, help="Simulator max_pairs_per_body (default 16; a sheet at "
                   "rest needs 4, the contact kernel runs one thread per slot)")
    p.add_argument("--no-graph", dest="graph", action="store_false")
    p.add_argument("--serial", dest="concurrent", action="store_false", help="the contact phase on one stream")
    p.add_argument("--filter-precision", default=None, choices=["float64", "float32"],
                   help="the per-step filters' plane tests (Simulator filter_precision; default the Simulator's)")
    p.add_argument("--no-random", dest="random", action="store_false", help="skip the random-order baseline")
    p.add_argument("--random-max", type=float, default=1e7, help="largest size that also runs the random-order baseline")
    p.add_argument("--no-split", dest="split", action="store_false", help="skip the per-phase split")
    p.add_argument("--json", default="bench_bonded_sheet.json")
    args = p.parse_args(argv)
    wp.init()
    args.device = args.device or ("cuda:0" if wp.get_cuda_device_count() else "cpu")
    cuda = wp.get_device(args.device).is_cuda
    args.steps = args.steps or (2000 if cuda else 200)
    dev = wp.get_device(args.device)
    results = []
    out = dict(device=dict(name=dev.name, alias=dev.alias, is_cuda=cuda, warp=wp.__version__,
                           host=platform.node(), python=sys.version.split()[0]),
               settings=dict(mesh=args.mesh, placement=args.placement, steps=args.steps, block=args.block,
                             max_pairs_per_body=args.max_pairs,
                             graph=args.graph, concurrent=args.concurrent, filter_precision=args.filter_precision,
                             pre_broken_fraction=args.broken, cell=1.0, thickness=0.5,
                             radius=0.02, young=5e9, sigma_t=0.6e6, damping_ratio=0.1),
               results=results)
    for n in args.sizes:
        for order, precision in [(o, pr) for o in (["morton", "random"] if args.random and n <= args.random_max
                                                   else ["morton"]) for pr in args.precision]:
            r = bench_one(int(n), args, order, precision)
            results.append(r)
            tmp = f"{args.json}.tmp"  # rewritten after every run, write-then-rename: a crash keeps what was measured
            with open(tmp, "w") as fh:
                json.dump(out, fh, indent=1)
            os.replace(tmp, args.json)
            print(f"{order:7s} {precision:7s} N={r['elements']:>9d} bonds={r['bonds']:>9d} pts={r['bond_points']:>9d} "
                  f"step={r['step_s'] * 1e3:9.4f} ms  {r['element_steps_per_s']:.3e} el-steps/s  "
                  f"{r['bond_point_steps_per_s']:.3e} pt-steps/s", flush=True)
    print()
    hdr = f"{'order':7s} {'precision':9s} {'elements':>9s} {'step [ms]':>10s} {'el-steps/s':>11s} {'pt-steps/s':>11s} " \
          f"{'bonds-only el/s':>15s} " + " ".join(f"{k:>10s}" for k in
                                                  ("contact", "list*", "bonds", "integr",
                                                   "rebuild*")) + f" {'lists/step':>10s}"
    print(hdr)
    for r in results:
        sp = r.get("split_s", {})
        line = (f"{r['order']:7s} {r['precision']:9s} {r['elements']:>9d} {r['step_s'] * 1e3:10.4f} {r['element_steps_per_s']:11.3e} "
                f"{r['bond_point_steps_per_s']:11.3e} "
                f"{r.get('bond_phase_alone', {}).get('element_steps_per_s', float('nan')):15.3e} ")
        line += " ".join(f"{sp.get(k, float('nan')) * 1e3:10.4f}" for k in
                         ("contact", "list", "bonds", "integrate", "rebuild_pairs"))
        print(line + f" {r.get('lists_per_step', 1.0):10.3f}")
    print("phase columns: ms per step (list*: one sub-contact listing, done at each rebuild or when a body moved half "
          "the list margin; rebuild*: one pair-list rebuild, done every 20 steps or on a skin trigger)")
    for n in args.sizes:
        rs = {r["order"]: r for r in results if r["elements"] and abs(r["elements"] - n) < 0.05 * n
              and r["precision"] == args.precision[0]}
        if "random" in rs and "morton" in rs:
            print(f"N≈{int(n)}: Morton order is {rs['random']['step_s'] / rs['morton']['step_s']:.2f}× faster "
                  f"than random order (full step)")
    for r in results:
        for key in ("contact_kernels_s", "list_kernels_s"):
            for name, t in r.get(key, {}).items():
                print(f"{r['order']:7s} {r['precision']:7s} {r['elements']:>9d} {key[:-10]} kernel {name}: {1e3 * t:.4f} ms")
    print(f"wrote {args.json}")
    return out


if __name__ == "__main__":
    main()
