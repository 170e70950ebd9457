"""Pour-scene throughput: body-steps per second and a per-phase time split (issue 2 benchmark).

    python benchmarks/bench_pour.py --device cuda:0 --sizes 1e3 1e4 1e5 1e6 --out bench_pour.json

Each size: a settled, dense pile of mixed dilated polyhedra (cubes, hexagonal prisms, hulls) in an
open box, made by tiling the pile of benchmarks/data/pile_tile.npz (benchmarks/pile_tile.py; see
build()). `--warmup` steps (default 300) only re-form the tangential history and let the tile seams
relax, then the steps are timed. Reported per size (medians of `--repeats`):
- step_graph: a block of steps captured in one CUDA graph (on CPU: direct launches), list
  rebuilds included as they fall due (device-side decision); the median block, so with few
  repeats it is a block with a rebuild or one without by how the blocks fall (the pair list is
  rebuilt every rebuild_interval steps); `step_graph_mean_s` (`mean_steps_per_s`) is the mean
  of the same blocks and `blocks_with_rebuild` counts those that held one: with repeats a
  multiple of rebuild_interval / block the mean is the long-run step;
- step_direct: the same steps launched one by one from Python (the baseline of this run);
- lists_per_step: sub-contact lists made per step while timing (at pair-list rebuilds and when a
  body used up half the list margin);
- phase split, each phase launched alone in a loop and synchronised: pair-list rebuild, contact
  forces of a step that keeps its sub-contact list, making that list (`phase_list_s`),
  integration (with the motion check; the pass zeroes the forces); on CUDA also both per kernel
  (median over steps, from CUDA events: `contact_kernels_s`, `list_kernels_s`, and the rebuild's
  kernels, copies and fills with the HashGrid's own kernels, `rebuild_kernels_s`: Warp does not
  time the HashGrid's radix sorts, which are the rest of `phase_rebuild_s` with the launch gaps);
- the contact state after timing (one extra step with diagnostics): listed pairs, touching pairs
  (≥ 1 sub-contact, each pair once, walls included), per grain, sub-contacts per touching pair, and
  `escaped`, the grains whose COM left the box.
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

from dpdem_warp.builder import ModelBuilder
from dpdem_warp.simulator import Simulator
from cuda_timing import kernel_times
from pile_tile import (REFERENCE_SPEED, TILE_PATH, WALL, add_container, contact_stats, extents, input_pose, load_tile,
                       pile_kinds, pile_material)


def build(n: int, device: str, tile_path=TILE_PATH):
    """Exactly n grains: k × k copies of the settled tile (k = ceil(sqrt(n / tile grains))) side by side
    at a pitch of the tile side, in ONE container (floor + 4 walls) around the set, tile walls removed.
    Every copy keeps its lowest ~n / k² grains (by COM height; the first n mod k² copies one more), so
    the pile is uniform and what remains is still supported. Grains keep their settled poses and
    velocities. No gap at the seams: the committed tile's solids reach at most 0.66 mm past its walls,
    both sides together (pile_tile.seam_report), about their overlap with the floor (0.45 mm).
    Frame: floor top at z = 0, the set centred on x = y = 0 [m]."""
    tile = load_tile(tile_path)
    kinds = pile_kinds()
    b = ModelBuilder()
    ice = b.add_material(pile_material())
    m = len(tile["kind"])
    k = 1 + math.isqrt(-(-n // m) - 1)  # smallest k with k² tiles ≥ n grains
    side = float(tile["side"])
    centres = (np.arange(k) - 0.5 * (k - 1)) * side
    cx, cy = np.meshgrid(centres, centres, indexing="ij")
    shift = np.stack([cx.ravel(), cy.ravel(), np.zeros(k * k)], axis=1)
    keep = np.full(k * k, n // (k * k)) + (np.arange(k * k) < n % (k * k))
    rank = np.empty(m, dtype=np.int64)
    rank[np.argsort(tile["x"][:, 2], kind="stable")] = np.arange(m)
    mask = rank[None, :] < keep[:, None]  # (copy, tile grain)
    copy, grain = np.nonzero(mask)
    kind = tile["kind"][grain].astype(np.int64)
    _, hi = extents(kinds, tile["kind"], tile["x"], tile["q"])
    add_container(b, ice, k * side, float(hi[:, 2].max()) + 0.2)
    pos, quat = input_pose(kinds, kind, tile["x"][grain] + shift[copy], tile["q"][grain])
    b.add_bodies(kinds, pos, ice, orientation=quat, shape_index=kind, velocities=tile["v"][grain],
                 angular_velocities=tile["w"][grain], name_prefix="grain")
    return b.finalize(device)


def timed_each(fn, repeats: int, device: str) -> list[float]:
    """Wall time of each of `repeats` synchronised calls of fn() [s]."""
    out = []
    for _ in range(repeats):
        wp.synchronize_device(device)
        t0 = time.perf_counter()
        fn()
        wp.synchronize_device(device)
        out.append(time.perf_counter() - t0)
    return out


def timed(fn, repeats: int, device: str) -> float:
    """Median wall time of fn() [s], synchronised."""
    return float(np.median(timed_each(fn, repeats, device)))


def bench_size(n: int, device: str, block: int, warmup: int, repeats: int, **options) -> dict:
    """options: Simulator keywords (rebuild_interval, list_margin, list_margin_max, list_steps)."""
    t0 = time.perf_counter()
    model, state = build(n, device)
    sim = Simulator(model, state, reference_speed=REFERENCE_SPEED, block_steps=block,
                    **{k: v for k, v in options.items() if v is not None})
    setup = time.perf_counter() - t0
    sim.run(warmup)  # re-forms tangential history, relaxes the seams; compiles kernels, captures the graph
    c = sim.collision
    res = dict(bodies=model.n_bodies, setup_s=setup, dt=sim.dt, block_steps=sim.block_steps, grid_dims=c.grid_dims,
               max_pairs_per_body=c.M, rebuild_interval=c.interval, skin=sim.skin, list_margin=c.list_margin,
               list_margin_max=getattr(c, "list_margin_max", None), list_horizon_s=getattr(c, "list_horizon", None))
    lists0 = int(c.lists_made.numpy()[0]) if hasattr(c, "lists_made") else 0
    rebuilds0 = c.n_rebuilds
    launches0 = dict(getattr(sim, "graph_launches", {}))
    blocks, rebuilt = [], 0  # each timed block's wall time; the blocks that held a rebuild
    for _ in range(repeats):
        before = c.n_rebuilds
        blocks += timed_each(sim._run_block, 1, device)
        rebuilt += int(c.n_rebuilds > before)
    res["step_graph_s"] = float(np.median(blocks)) / sim.block_steps
    # the mean over the timed blocks, rebuilds and listings included: the long-run step where the
    # blocks timed span whole rebuild intervals (repeats a multiple of rebuild_interval / block)
    res["step_graph_mean_s"] = float(np.sum(blocks)) / (repeats * sim.block_steps)
    res["blocks_with_rebuild"] = rebuilt if sim.use_graph else None  # counted on the host between captured blocks
    if launches0:  # captured launches while timing, of the lean graph and the full one (absent before 2026-12-14)
        res["graph_launches"] = {k: sim.graph_launches[k] - v for k, v in launches0.items()}
    if sim.use_graph:  # rebuilds between blocks, counted on the host (interval or skin trigger)
        res["rebuilds_per_step"] = (c.n_rebuilds - rebuilds0) / (repeats * sim.block_steps)
    if hasattr(c, "lists_made"):  # sub-contact lists made per step while timing (rebuilds and motion)
        res["lists_per_step"] = (int(c.lists_made.numpy()[0]) - lists0) / (repeats * sim.block_steps)
    if hasattr(c.motion, "margin"):  # the bodies' list margins at the last listing [m] (absent before 2026-12-13)
        margin = c.motion.margin.numpy()
        res["list_margin_median"], res["list_margin_max_used"] = float(np.median(margin)), float(margin.max())
        res["bodies_above_list_margin"] = int((margin > c.list_margin).sum())
    use_graph = sim.use_graph
    sim.use_graph = False
    res["step_direct_s"] = timed(sim._run_block, max(1, repeats // 2), device) / sim.block_steps
    sim.use_graph = use_graph
    # the phase loops below integrate stale forces and load tangential springs without motion: keep
    # the timed pose to count its contacts afterwards
    pose = {k: wp.clone(getattr(state, k)) for k in ("x", "q", "v", "w")}
    reps = sim.block_steps
    res["phase_rebuild_s"] = timed(lambda: [c.rebuild(state, sim.bodies) for _ in range(reps)], repeats, device) / reps
    cuda = wp.get_device(device).is_cuda
    if cuda:  # per kernel, copy and fill of the rebuild, the HashGrid's kernels but not its sorts [s per rebuild]
        res["rebuild_kernels_s"] = kernel_times(lambda: c.rebuild(state, sim.bodies), reps, wp.TIMING_ALL)
    res["phase_contact_s"] = timed(lambda: [c.contact(sim.bodies, sim.law) for _ in range(reps)], repeats, device) / reps
    if cuda:  # per kernel of the contact phase (steps that keep their list), from CUDA events [s per step]
        res["contact_kernels_s"] = kernel_times(lambda: c.contact(sim.bodies, sim.law), reps)
    if hasattr(c, "list_contacts"):  # making the sub-contact list (cull + candidates), per listing
        res["phase_list_s"] = timed(lambda: [c.list_contacts(sim.bodies) for _ in range(reps)], repeats, device) / reps
        if cuda:
            res["list_kernels_s"] = kernel_times(lambda: c.list_contacts(sim.bodies), reps)
        c.list_due.fill_(1)  # the loops left the two sides of the buffer with different lists: list again

    def integrate():
        for _ in range(reps):
            sim.integrate()
    res["phase_integrate_s"] = timed(integrate, repeats, device) / reps
    sim.check()
    res["body_steps_per_s"] = model.n_bodies / res["step_graph_s"]
    res["steps_per_s"] = 1.0 / res["step_graph_s"]
    res["mean_steps_per_s"] = 1.0 / res["step_graph_mean_s"]
    res["graph_speedup_vs_direct"] = res["step_direct_s"] / res["step_graph_s"]
    for k, a in pose.items():
        wp.copy(getattr(state, k), a)
    res.update(contact_stats(sim))
    x = state.x.numpy()
    half = x[2, 0] - WALL / 2  # body 2 is the +x wall (add_container)
    grain = x[model.body_kind == 0]
    res["escaped"] = int(((np.abs(grain[:, :2]) > half).any(axis=1) | (grain[:, 2] < 0)).sum())
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--sizes", nargs="+", type=float, default=[1e3, 1e4])
    ap.add_argument("--block", type=int, default=50, help="steps per captured graph")
    ap.add_argument("--warmup", type=int, default=300, help="steps before timing (the pile is settled already)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--rebuild-interval", type=int, default=None, help="steps between pair-list rebuilds at most")
    ap.add_argument("--list-margin", type=float, default=None, help="least list margin of a body [m]")
    ap.add_argument("--list-margin-max", type=float, default=None, help="most list margin of a body [m]")
    ap.add_argument("--list-steps", type=int, default=None, help="steps a body's list margin lasts at its speed")
    ap.add_argument("--serial", dest="concurrent", action="store_const", const=False, default=None,
                    help="the contact phase on one stream")
    ap.add_argument("--filter-precision", default=None, choices=["float64", "float32"],
                    help="the per-step filters' plane tests (Simulator filter_precision)")
    # (each None: the Simulator's default)
    ap.add_argument("--out", default="bench_pour.json")
    args = ap.parse_args()
    wp.init()
    dev = wp.get_device(args.device)
    info = dict(device=args.device, device_name=dev.name, warp=wp.__version__, host=platform.node(),
                block=args.block, warmup=args.warmup, repeats=args.repeats, precision="float64",
                options=dict(rebuild_interval=args.rebuild_interval, list_margin=args.list_margin,
                             list_margin_max=args.list_margin_max, list_steps=args.list_steps,
                             concurrent=args.concurrent, filter_precision=args.filter_precision),
                date=time.strftime("%Y-%m-%d %H:%M:%S"))
    tile = load_tile()
    info["tile"] = dict(path=str(TILE_PATH.relative_to(TILE_PATH.parents[2])), bodies=len(tile["kind"]),
                        side_m=float(tile["side"]), seed=int(tile["seed"]),
                        ke_ratio=float(tile["ke_final"] / tile["ke_peak"]))
    rows = []
    for n in args.sizes:
        r = bench_size(int(n), args.device, args.block, args.warmup, args.repeats, **info["options"])
        rows.append(r)
        with open(args.out, "w") as f:  # rewritten after every size: a crash keeps what was measured
            json.dump(dict(info=info, results=rows), f, indent=1)
    print(f"\npour benchmark on {dev.name} ({args.device}), Warp {wp.__version__}, float64, medians of {args.repeats}")
    print(f"{'bodies':>9} {'body-steps/s':>13} {'steps/s':>9} {'mean':>9} {'rebuilt':>7} {'graph/direct':>12} {'rebuild':>9} {'contact':>9} "
          f"{'list':>9} {'lists/step':>10} {'integrate':>9} {'touch/body':>10}  (phase times per call, ms)")
    for r in rows:
        print(f"{r['bodies']:>9d} {r['body_steps_per_s']:>13.3e} {r['steps_per_s']:>9.0f} {r['mean_steps_per_s']:>9.0f} "
              f"{'-' if r['blocks_with_rebuild'] is None else r['blocks_with_rebuild']:>3}/{args.repeats:<3d} "
              f"{r['graph_speedup_vs_direct']:>12.2f} "
              f"{1e3 * r['phase_rebuild_s']:>9.3f} {1e3 * r['phase_contact_s']:>9.3f} "
              f"{1e3 * r.get('phase_list_s', 0.0):>9.3f} {r.get('lists_per_step', 1.0):>10.3f} "
              f"{1e3 * r['phase_integrate_s']:>9.3f} "
              f"{r['touching_pairs_per_body']:>10.2f}")
        for key in ("contact_kernels_s", "list_kernels_s", "rebuild_kernels_s"):
            for name, t in r.get(key, {}).items():
                print(f"{'':>9} {key[:-10]} kernel {name}: {1e3 * t:.3f} ms")


if __name__ == "__main__":
    main()
