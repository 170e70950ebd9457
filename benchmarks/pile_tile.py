"""Settled pile tile for the pour benchmark: mixed dilated polyhedra poured into a square box with
walls and run until they rest; bench_pour.py tiles it to any size.

    python benchmarks/pile_tile.py [--bodies 1120] [--side 1.72] [--seed 0] [--out benchmarks/data/pile_tile.npz]

Frames and units: SI; z up, the tile's inner box is side × side centred on x = y = 0 with the floor
top at z = 0. Per body the npz holds `kind` (index into pile_kinds()), `x` (COM) [m], `q` (body
principal frame -> world, x, y, z, w), `v` [m/s] and `w` (world frame) [rad/s], i.e. the
simulator state; scalars: `side` [m], `seed`, `dt` [s], `steps`, `sim_time` [s], `ke_peak` and
`ke_final` [J], `wall_s` (generation wall time), `commit` (git describe of the code that made it),
the settings of generate() (`dt_factor`, `drop_speed`, `ke_stop`, `max_time`), the contact counts
of contact_stats() and the seam measures of seam_report().
Bit-reproducible on the CPU from the seed.
"""
from __future__ import annotations

import argparse
import math
import subprocess
import time
from pathlib import Path

import numpy as np
import warp as wp
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from dpdem_warp import shapes
from dpdem_warp.builder import ModelBuilder
from dpdem_warp.generators import pour
from dpdem_warp.materials import Material
from dpdem_warp.simulator import Simulator

TILE_PATH = Path(__file__).resolve().parent / "data" / "pile_tile.npz"
WALL = 0.2  # container wall and floor thickness [m]
REFERENCE_SPEED = 2.0  # bench_pour's contact law: impacts below this [m/s], restitution exact at it


def pile_kinds() -> list:
    """The benchmark's shape kinds: 0.1 m cube (r = 0.01 m), hexagonal prism, 10-point hull."""
    return [shapes.box((0.1, 0.1, 0.1), 0.01), shapes.regular_prism(6, 0.06, 0.08, 0.01),
            shapes.convex_hull(np.random.default_rng(3).normal(0, 0.03, (10, 3)), 0.006)]


def pile_material() -> Material:
    """Grain and wall material: ice-like density, soft contact modulus, μ = 0.3, e = 0.3."""
    return Material("ice", 917.0, 1e8, 0.3, friction=0.3, restitution=0.3)


def add_container(b: ModelBuilder, material: int, side: float, height: float) -> None:
    """Fixed floor and four walls (boxes, r = 0.01 m) around an inner side × side × height box
    centred on x = y = 0, floor top at z = 0, open top [m]."""
    t, h = WALL, height
    for size, at in [((side + 2 * t, side + 2 * t, t), (0, 0, -t / 2)),
                     ((t, side + 2 * t, h), (-(side + t) / 2, 0, h / 2)),
                     ((t, side + 2 * t, h), ((side + t) / 2, 0, h / 2)),
                     ((side, t, h), (0, -(side + t) / 2, h / 2)), ((side, t, h), (0, (side + t) / 2, h / 2))]:
        b.add_body(shapes.box(size, 0.01), material, position=at, kind="fixed", name="wall")


def input_pose(kinds: list, kind: np.ndarray, x: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Shape input-frame positions (n, 3) [m] and orientations (n, 4) that ModelBuilder.add_bodies
    needs to put each body's COM at x with principal frame q (inverse of the builder's map)."""
    to_body = Rotation.from_matrix(np.array([k.rotation for k in kinds])).inv()  # input -> body frame
    r_in = Rotation.from_quat(q) * to_body[kind]
    return x - r_in.apply(np.array([k.com for k in kinds])[kind]), r_in.as_quat()


def extents(kinds: list, kind: np.ndarray, x: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact axis-aligned bounds (lo, hi), each (n, 3) [m], of the dilated solids."""
    lo, hi = np.empty_like(x), np.empty_like(x)
    rot = Rotation.from_quat(q)
    for s, k in enumerate(kinds):
        m = kind == s
        world = np.einsum("nij,vj->nvi", rot[m].as_matrix(), k.vertices)
        lo[m] = x[m] + world.min(axis=1) - k.radius
        hi[m] = x[m] + world.max(axis=1) + k.radius
    return lo, hi


def kinetic_energy(model, state) -> float:
    """Translational + rotational kinetic energy of the dynamic bodies [J]."""
    s = state.numpy()
    dyn = model.body_kind == 0
    w_body = Rotation.from_quat(s["q"][dyn]).apply(s["w"][dyn], inverse=True)
    return float(0.5 * (model.mass[dyn] * (s["v"][dyn] ** 2).sum(axis=1)).sum()
                 + 0.5 * (model.inertia_host[dyn] * w_body ** 2).sum())


def contact_stats(sim: Simulator) -> dict:
    """Listed pairs, touching pairs (≥ 1 sub-contact; each pair once, walls included), touching
    pairs per dynamic body, sub-contacts per touching pair and candidate features listed per body
    (the fill of the sub-contact list, against its *_candidates_per_body), from ONE extra direct step with
    the narrow-phase diagnostics on. Leaves the simulator one step further (odd parity): call last."""
    c = sim.collision
    c.enable_diagnostics()
    sim.step()
    sim.check()
    count = c.diag.count.numpy()
    touching = count > 0
    n_dyn = int((sim.model.body_kind == 0).sum())
    out = dict(pairs=int(c.pairs.count.numpy().sum()), touching_pairs=int(touching.sum()),
               touching_pairs_per_body=float(touching.sum() / n_dyn),
               sub_contacts_per_touching_pair=float(count[touching].mean()) if touching.any() else 0.0)
    used = c.hist[c.parity].used.numpy()  # candidate features listed by that step: vertex, edge pairs
    if len(used) >= 2:  # (revisions before the per-feature kernels kept one history count)
        out.update(vertex_candidates_per_body=float(used[0] / sim.model.n_bodies),
                   edge_candidates_per_body=float(used[1] / sim.model.n_bodies))
    if len(used) >= 3:  # vertex entries left by that step's screen
        out["vertex_screened_per_body"] = float(used[2] / sim.model.n_bodies)
    # edge pairs the planes pass tested in that step (the count's crossings)
    if hasattr(c.edge_work, "crossing"):  # (absent in trees without the count's queue: branch next/live-beside)
        out["crossing_pairs_per_body"] = float(c.edge_work.crossing.n.numpy()[0] / sim.model.n_bodies)
    out["kept_crossing_pairs_per_body"] = float(c.edge_work.kept.numpy()[0] / sim.model.n_bodies)
    if hasattr(c.edge_work, "live"):  # items the count tests each step (those that may cross, since 2026-12-14)
        out["live_items_per_body"] = float(c.edge_work.live.n.numpy()[0] / sim.model.n_bodies)
        out["items_per_body"] = float(c.edge_work.n.numpy()[0] / sim.model.n_bodies)
    return out


def seam_report(tile: dict) -> dict:
    """Overlap at the seam between the tile and its copy shifted by one side in +x or +y:
    `seam_min_distance` [m], the smallest centre distance across the seam, and `seam_min_gap` [m],
    the smallest centre distance minus the sum of bounding radii (< 0: the bounding spheres overlap,
    as touching neighbours' do anyway); `seam_overlap_bound` [m], the largest protrusion of a
    dilated solid beyond the +wall plus that beyond the -wall, an upper bound on any surface
    overlap across the seam (exact support functions)."""
    kinds = pile_kinds()
    kind, x, q, side = tile["kind"], tile["x"], tile["q"], float(tile["side"])
    lo, hi = extents(kinds, kind, x, q)
    bound = np.array([k.bounding_radius for k in kinds])[kind]
    tree = cKDTree(x)
    dist, gap, overlap = np.inf, np.inf, 0.0
    for axis in (0, 1):
        shift = np.zeros(3)
        shift[axis] = side
        d, j = tree.query(x + shift, k=8)  # nearest partners of each shifted centre
        dist = min(dist, float(d.min()))
        gap = min(gap, float((d - bound[:, None] - bound[j]).min()))
        overlap = max(overlap, max(hi[:, axis].max() - side / 2, 0.0) + max(-side / 2 - lo[:, axis].min(), 0.0))
    return dict(seam_min_distance=dist, seam_min_gap=gap, seam_overlap_bound=overlap)


def load_tile(path: Path = TILE_PATH) -> dict:
    with np.load(path) as f:
        return {k: f[k] for k in f.files}


def generate(bodies: int, side: float, seed: int, dt_factor: float, drop_speed: float, max_time: float,
             check_every: int, ke_stop: float, device: str = "cpu") -> dict:
    """Pour `bodies` grains (random kinds and orientations, bounding spheres just apart on a lattice)
    into the side × side box and run until KE < ke_stop × its peak (checked every `check_every`
    steps) or max_time [s] of simulated time. dt = dt_factor × the stable limit for impacts up to
    drop_speed [m/s] (the top of the lattice falls about 1.5 m); the damping is calibrated at the
    benchmark's REFERENCE_SPEED so the pile rests under the benchmark's contact law."""
    kinds = pile_kinds()
    b = ModelBuilder()
    mat = b.add_material(pile_material())
    spacing = 2.02 * max(k.bounding_radius for k in kinds)
    nx = int((side - 2 * max(k.bounding_radius for k in kinds)) // spacing) + 1
    height = (math.ceil(bodies / nx**2) + 1) * spacing
    add_container(b, mat, side, height)
    grains = np.array(pour(b, kinds, mat, bodies, (side, side, height), spacing=spacing, base_height=0.02,
                           speed=0.1, seed=seed))
    model, state = b.finalize(device)
    sim = Simulator(model, state, dt_factor=dt_factor, reference_speed=drop_speed, calibration_speed=REFERENCE_SPEED)
    t0 = time.perf_counter()
    peak = ke = kinetic_energy(model, state)
    while sim.time < max_time:
        sim.run(check_every)
        ke = kinetic_energy(model, state)
        peak = max(peak, ke)
        pairs = int(sim.collision.pairs.count.numpy().sum())
        print(f"t={sim.time:.3f} s  KE={ke:.4g} J  KE/peak={ke / peak:.2e}  pairs={pairs}"
              f"  wall {time.perf_counter() - t0:.0f} s", flush=True)
        if ke < ke_stop * peak:
            break
    wall = time.perf_counter() - t0
    s = state.numpy()
    lut = np.zeros(len(model.shapes), dtype=np.int8)
    lut[[b.add_shape(k) for k in kinds]] = np.arange(len(kinds))  # builder shape index -> kind
    tile = dict(kind=lut[model.body_shape_host[grains]], x=s["x"][grains].copy(), q=s["q"][grains].copy(),
                v=s["v"][grains].copy(), w=s["w"][grains].copy(), side=side, seed=seed, dt=sim.dt,
                steps=sim.steps_done, sim_time=sim.time, ke_peak=peak, ke_final=ke, wall_s=wall, dt_factor=dt_factor,
                drop_speed=drop_speed, ke_stop=ke_stop, max_time=max_time)
    tile.update(contact_stats(sim))
    tile.update(seam_report(tile))
    return tile


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bodies", type=int, default=1120,
                    help="grains; ~1.1e3 makes 1e3..1e6 fill k×k tiles to ≥ 89 %% (see bench_pour.build)")
    ap.add_argument("--side", type=float, default=1.72, help="inner box side [m]; 1.72 m gives ~5 layers")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dt-factor", type=float, default=0.25)
    ap.add_argument("--drop-speed", type=float, default=6.0, help="largest impact speed of the pour [m/s]")
    ap.add_argument("--max-time", type=float, default=1.0, help="cap on simulated time [s]")
    ap.add_argument("--check-every", type=int, default=500, help="steps between kinetic-energy checks")
    ap.add_argument("--ke-stop", type=float, default=1e-4, help="stop when KE < this × peak KE")
    ap.add_argument("--out", type=Path, default=TILE_PATH)
    args = ap.parse_args()
    wp.init()
    tile = generate(args.bodies, args.side, args.seed, args.dt_factor, args.drop_speed, args.max_time,
                    args.check_every, args.ke_stop)
    tile["commit"] = subprocess.run(["git", "describe", "--always", "--dirty"], capture_output=True, text=True,
                                    cwd=TILE_PATH.parent).stdout.strip()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(args.out, **tile)
    lo, hi = extents(pile_kinds(), tile["kind"], tile["x"], tile["q"])
    print(f"\n{len(tile['kind'])} bodies settled in {tile['wall_s']:.0f} s wall ({tile['steps']} steps, "
          f"{tile['sim_time']:.3f} s simulated, dt {tile['dt']:.3g} s); "
          f"KE/peak {tile['ke_final'] / tile['ke_peak']:.2e}; top {hi[:, 2].max():.3f} m, "
          f"mean COM height {tile['x'][:, 2].mean():.3f} m, floor overlap {max(0, -lo[:, 2].min()) * 1e3:.3f} mm")
    print(f"pairs listed {tile['pairs']}, touching {tile['touching_pairs']} ({tile['touching_pairs_per_body']:.2f} per body), "
          f"{tile['sub_contacts_per_touching_pair']:.2f} sub-contacts per touching pair")
    print(f"seams: min centre distance {tile['seam_min_distance'] * 1e3:.1f} mm, "
          f"minus bounding radii {tile['seam_min_gap'] * 1e3:.1f} mm, "
          f"surface overlap bound {tile['seam_overlap_bound'] * 1e3:.3f} mm")
    print(f"wrote {args.out} ({args.out.stat().st_size / 1024:.0f} KiB)")


if __name__ == "__main__":
    main()
