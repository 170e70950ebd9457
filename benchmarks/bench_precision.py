"""Bond strain precision against speed (SPEC §7): the representations a bonded step could use,
measured on a level-ice sheet moved far from the origin. A study, not a test: the product uses
`mixed` by default and offers `f64` (kernels/bond.py), and tests/test_bonds.py pins the
rigid-motion strain of both below 1e-9.

Options, each giving every bond point's relative displacement d = p_j − p_i (body-i frame) and
its strains ε_n = d·n / L_c, ε_t = |d − (d·n) n| / L_c with the bisector normal n:
  f64        poses float64, the relative transform of the bond (q_rel = q_i⁻¹ q_j q_ji,
             δ = R_iᵀ(x_j − x_i) + R_iᵀ R_j t_ji) and the points in float64: the product's
             `precision="float64"`;
  mixed      poses float64, q_rel and δ formed in float64, then the per-point work in float32
             (the product's default, `precision="mixed"`, BondSet.finalize);
  f32-rel    poses stored in float32, the same relative transform in float32;
  f32-world  poses stored in float32, each point carried to the world by both bodies
             (x + R p) and the two world points differenced (the naive form).
Per-point constants (p, n0, 1/L_c) are float32 in all four, as in the product.

Cases, after the sheet is moved rigidly (rotation 0.9 rad about a skew axis, then a shift of
length D along a skew direction):
  rigid      nothing else: every strain is exactly 0, so max |ε| is the error;
  stretch    a uniform stretch ε0 = 1e-5 along the sheet's x before the move (a tenth of the
             failure strain σ_t/E of the default ice): error of ε_n against `f64` at D = 0,
             relative to ε0.
Speed: the per-bond strain kernel of each option (one thread per bond, all points, the strains
stored), medians of timed launches on the device given; the ratio to `f64` in the same run.
Calibration: the virtual tests of dpdem_warp.calibration (three-point bending of a square and a
Voronoi beam, uniaxial tension) with the product's bond kernel in `float64` and in `mixed`:
the relative difference of E, strength and peak load.

    python benchmarks/bench_precision.py                       # 1e4-cell sheet, CPU
    python benchmarks/bench_precision.py --device cuda:0 --cells 1e6 --json out.json
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time

import numpy as np
import warp as wp
from scipy.spatial.transform import Rotation

from bench_bonded_sheet import build
from dpdem_warp import calibration as cal
from dpdem_warp.bonds import BondMaterial
from dpdem_warp.kernels import bond as kb

OPTIONS = ("f64", "mixed", "f32-rel", "f32-world")
SHIFTS = (0.0, 1e2, 1e3, 1e4, 1e5)  # D [m]
STRETCH = 1e-5
ROTATION = Rotation.from_rotvec(0.9 * np.array([1.0, 2.0, 3.0]) / math.sqrt(14.0))
DIRECTION = np.array([3.0, -2.0, 1.0]) / math.sqrt(14.0)


def strain_kernel(option: str):
    """Per bond b: the strains (ε_n, ε_t) of its points pstart[b] .. pstart[b+1]−1 into out."""
    f64 = option == "f64"
    mixed = option == "mixed"
    world = option == "f32-world"
    law64, law32 = kb.POINT_LAW[False], kb.POINT_LAW[True]

    @wp.kernel(module="unique")
    def bond_strains(x64: wp.array(dtype=wp.vec3d), q64: wp.array(dtype=wp.quatd), x32: wp.array(dtype=wp.vec3f),
                     q32: wp.array(dtype=wp.quatf), body: wp.array(dtype=wp.vec2i), q_ji: wp.array(dtype=wp.quatd),
                     t_ji: wp.array(dtype=wp.vec3d), normal: wp.array(dtype=wp.vec3f),
                     inv_lc: wp.array(dtype=wp.float32), pstart: wp.array(dtype=wp.int32),
                     point: wp.array(dtype=wp.vec3f), out: wp.array(dtype=wp.vec2d)):
        b = wp.tid()
        i = body[b][0]
        j = body[b][1]
        p0 = pstart[b]
        if wp.static(f64):
            qi = q64[i]
            q_ij = wp.quat_inverse(qi) * q64[j]
            q_rel = q_ij * q_ji[b]
            delta = wp.quat_rotate_inv(qi, x64[j] - x64[i]) + wp.quat_rotate(q_ij, t_ji[b])
            qv = wp.vec3d(q_rel[0], q_rel[1], q_rel[2])
            qw2 = wp.float64(2.0) * q_rel[3]
            n0 = wp.vec3d(normal[b])
            nb = wp.normalize(n0 + wp.quat_rotate(q_rel, n0))
            il = wp.float64(inv_lc[b])
            one = wp.float64(1.0)
            for k in range(pstart[b + 1] - p0):  # the product's point law, with D11 = D22 = 1: σ = ε_n
                d, s, tau = law64(one, one, wp.vec3d(point[p0 + k]), delta, qv, qw2, nb, il)
                out[p0 + k] = wp.vec2d(s, wp.length(tau))
        else:
            q_rel = wp.quatf()
            delta = wp.vec3f()
            qi = q32[i]
            qj = q32[j]
            qji = wp.quatf(q_ji[b])
            tji = wp.vec3f(t_ji[b])
            if wp.static(mixed):
                qi64 = q64[i]
                q_ij64 = wp.quat_inverse(qi64) * q64[j]
                q_rel = wp.quatf(q_ij64 * q_ji[b])
                delta = wp.vec3f(wp.quat_rotate_inv(qi64, x64[j] - x64[i]) + wp.quat_rotate(q_ij64, t_ji[b]))
            else:
                q_ij = wp.quat_inverse(qi) * qj
                q_rel = q_ij * qji
                delta = wp.quat_rotate_inv(qi, x32[j] - x32[i]) + wp.quat_rotate(q_ij, tji)
            qv = wp.vec3f(q_rel[0], q_rel[1], q_rel[2])
            qw2 = wp.float32(2.0) * q_rel[3]
            n0 = normal[b]
            nb = wp.normalize(n0 + wp.quat_rotate(q_rel, n0))
            il = inv_lc[b]
            for k in range(pstart[b + 1] - p0):
                p = point[p0 + k]
                if wp.static(world):
                    pw_i = x32[i] + wp.quat_rotate(qi, p)
                    pw_j = x32[j] + wp.quat_rotate(qj, wp.quat_rotate(qji, p) + tji)
                    d = wp.quat_rotate_inv(qi, pw_j - pw_i)
                    dn = wp.dot(d, nb)
                    out[p0 + k] = wp.vec2d(wp.float64(dn * il), wp.float64(wp.length(d - dn * nb) * il))
                else:  # the product's float32 point law (its `mixed` precision)
                    one = wp.float32(1.0)
                    d, s, tau = law32(one, one, p, delta, qv, qw2, nb, il)
                    out[p0 + k] = wp.vec2d(wp.float64(s), wp.float64(wp.length(tau)))

    return bond_strains


KERNELS = {o: strain_kernel(o) for o in OPTIONS}


class Sheet:
    """The bonded sheet's bond arrays and its rest poses (float64, host)."""

    def __init__(self, cells: int, device: str):
        s = build(cells, device, "hex", "morton", "moment", 0.0, precision="float64")  # `f64` is checked against it
        self.device = device
        self.phase, self.state = s["phase"], s["state"]
        self.n_bodies = s["model"].n_bodies
        self.x0, self.q0 = self.state.x.numpy().copy(), self.state.q.numpy().copy()
        self.centre = self.x0.mean(axis=0)
        a = self.phase.arrays
        self.bond_args = [a.body, a.q_ji, a.t_ji, a.normal, a.inv_lc, a.pstart, a.point]
        self.out = wp.zeros(self.phase.n_points, dtype=wp.vec2d, device=device)
        self.poses = [wp.zeros(self.n_bodies, dtype=t, device=device) for t in (wp.vec3d, wp.quatd, wp.vec3f, wp.quatf)]

    def pose(self, shift: float, stretch: float):
        """Rest poses stretched by `stretch` along x about the centre, rotated, shifted by D."""
        x = self.x0.copy()
        x[:, 0] += stretch * (x[:, 0] - self.centre[0])
        x = ROTATION.apply(x - self.centre) + shift * DIRECTION
        q = (ROTATION * Rotation.from_quat(self.q0)).as_quat()
        return x, q

    def set_pose(self, x: np.ndarray, q: np.ndarray):
        for a, v in zip(self.poses, (x, q, x.astype(np.float32), q.astype(np.float32))):
            a.assign(v)

    def launch(self, option: str):
        wp.launch(KERNELS[option], self.phase.n_bonds, [*self.poses, *self.bond_args, self.out], device=self.device)

    def strains(self, option: str) -> np.ndarray:
        self.launch(option)
        return self.out.numpy().copy()

    def product_strains(self, x: np.ndarray, q: np.ndarray) -> np.ndarray:
        """ε per point from the product's bond kernel (BondPhase.probe) at these poses."""
        self.state.x.assign(x)
        self.state.q.assign(q)
        return self.phase.probe(self.state)["strain"]


def errors(sheet: Sheet) -> dict:
    x, q = sheet.pose(0.0, STRETCH)
    sheet.set_pose(x, q)
    ref = sheet.strains("f64")[:, 0]
    out = {"f64_vs_product": float(np.abs(ref - sheet.product_strains(x, q)[:, 0]).max()), "rows": []}
    for shift in SHIFTS:
        row = {"shift_m": shift}
        xr, qr = sheet.pose(shift, 0.0)
        xs, qs = sheet.pose(shift, STRETCH)
        for o in OPTIONS:
            sheet.set_pose(xr, qr)
            rigid = float(np.abs(sheet.strains(o)).max())
            sheet.set_pose(xs, qs)
            stretch = float(np.abs(sheet.strains(o)[:, 0] - ref).max() / STRETCH)
            row[o] = {"rigid_max_strain": rigid, "stretch_rel_error": stretch}
        out["rows"].append(row)
    return out


def speed(sheet: Sheet, repeats: int, launches: int) -> dict:
    x, q = sheet.pose(1e3, 0.0)
    sheet.set_pose(x, q)
    times = {o: [] for o in OPTIONS}
    for o in OPTIONS:
        sheet.launch(o)  # compile and load
    for _ in range(repeats):  # interleaved rounds
        for o in OPTIONS:
            wp.synchronize_device(sheet.device)
            t0 = time.perf_counter()
            for _ in range(launches):
                sheet.launch(o)
            wp.synchronize_device(sheet.device)
            times[o].append((time.perf_counter() - t0) / launches)
    med = {o: float(np.median(t)) for o, t in times.items()}
    return {o: {"launch_s": med[o], "vs_f64": med[o] / med["f64"]} for o in OPTIONS}


CALIBRATION_TESTS = {
    "three_point_bending_square": (lambda mat, p, dev: cal.three_point_bending(mat, device=dev, bond_precision=p),
                                   ("E_flex", "flexural_strength", "peak_load")),
    "three_point_bending_voronoi": (lambda mat, p, dev: cal.three_point_bending(mat, mesh="voronoi", cell_size=0.5,
                                                                               device=dev, bond_precision=p),
                                    ("E_flex", "flexural_strength", "peak_load")),
    "uniaxial_tension_square": (lambda mat, p, dev: cal.uniaxial(mat, mode="tension", device=dev, bond_precision=p),
                                ("E", "strength", "failure_strain")),
}


def calibration(device: str) -> dict:
    """The virtual tests with both bond-kernel precisions: each quantity and |mixed − float64| / |float64|."""
    mat = BondMaterial(young=5e9, poisson=0.3, sigma_t=0.6e6, cohesion=0.6e6, friction_angle_deg=30.0,
                       damping_ratio=0.1)
    out = {}
    for name, (run, keys) in CALIBRATION_TESTS.items():
        r = {p: run(mat, p, device) for p in ("float64", "mixed")}
        out[name] = {k: dict(float64=r["float64"][k], mixed=r["mixed"][k],
                             rel_diff=abs(r["mixed"][k] - r["float64"][k]) / abs(r["float64"][k])) for k in keys}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cells", type=float, default=1e4)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--launches", type=int, default=20)
    ap.add_argument("--no-calibration", dest="calibration", action="store_false",
                    help="skip the virtual tests with both bond-kernel precisions")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    wp.init()
    sheet = Sheet(int(args.cells), args.device)
    err = errors(sheet)
    spd = speed(sheet, args.repeats, args.launches)
    calib = calibration(args.device) if args.calibration else {}
    dev = wp.get_device(args.device)
    print(f"\nbond strain precision, {sheet.n_bodies} cells, {sheet.phase.n_points} bond points, "
          f"{dev.name} ({args.device}), Warp {wp.__version__}")
    print(f"f64 option against the product's kernel (stretch, D = 0): max |Δε_n| {err['f64_vs_product']:.1e}")
    print(f"{'D [m]':>8} " + " ".join(f"{o + ' rigid':>15} {o + ' stretch':>17}" for o in OPTIONS))
    for r in err["rows"]:
        print(f"{r['shift_m']:8.0e} " + " ".join(f"{r[o]['rigid_max_strain']:15.1e} {r[o]['stretch_rel_error']:17.1e}"
                                               for o in OPTIONS))
    print("strain kernel, median per launch: " + ", ".join(f"{o} {1e3 * s['launch_s']:.3f} ms ({s['vs_f64']:.2f})"
                                                           for o, s in spd.items()))
    for name, qs in calib.items():
        print(f"{name}, mixed against float64: " + ", ".join(f"{k} {q['float64']:.6g} ({q['rel_diff']:.1e})"
                                                               for k, q in qs.items()))
    if args.json:
        info = dict(device=dev.name, alias=args.device, warp=wp.__version__, host=platform.node(), cells=sheet.n_bodies,
                    bonds=sheet.phase.n_bonds, bond_points=sheet.phase.n_points, stretch=STRETCH,
                    rotation_rad=0.9, repeats=args.repeats, launches=args.launches,
                    date=time.strftime("%Y-%m-%d %H:%M:%S"))
        with open(args.json + ".tmp", "w") as f:
            json.dump(dict(info=info, errors=err, speed=spd, calibration=calib), f, indent=1)
        os.replace(args.json + ".tmp", args.json)


if __name__ == "__main__":
    main()
