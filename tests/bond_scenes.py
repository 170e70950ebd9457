"""Small bonded scenes shared by the bond tests: rows of bonded cubes (chains, bars, cantilevers)
cut by the same sheet generator as the ice scenes, and helpers to run them."""
from __future__ import annotations

import math
import os
from types import SimpleNamespace

import numpy as np
from scipy.spatial.transform import Rotation

from dpdem_warp.bonds import BondMaterial, BondSet
from dpdem_warp.builder import ModelBuilder
from dpdem_warp.calibration import AnchorPhase, DragPhase
from dpdem_warp.ice_sheet import add_sheet
from dpdem_warp.kernels.bond import DEFAULT_PRECISION
from dpdem_warp.materials import Material
from dpdem_warp.sheet import square_sheet
from dpdem_warp.simulator import Simulator

RHO, YOUNG, POISSON, RADIUS = 900.0, 5.0e9, 0.3, 0.02
SIGMA_T = 0.6e6


def bond_material(**kw) -> BondMaterial:
    d = dict(young=YOUNG, poisson=POISSON, sigma_t=SIGMA_T, cohesion=SIGMA_T, friction_angle_deg=30.0,
             damping_ratio=0.1)
    d.update(kw)
    return BondMaterial(**d)


def build(tess, material, placement="moment", kinds="dynamic", device="cpu", restitution=0.5, friction=0.3,
          log_capacity=None, radius=RADIUS, gravity=(0.0, 0.0, 0.0), precision=DEFAULT_PRECISION):
    """Bodies from a tessellation, bonds on every shared edge (bond kernel of the given
    precision); returns a namespace with model, state, phase (BondPhase), els (SheetElements),
    bonds (BondSet), tess."""
    b = ModelBuilder(gravity=gravity)
    m = b.add_material(Material("ice", RHO, material.young, material.poisson, friction=friction,
                                restitution=restitution))
    els = add_sheet(b, tess, radius, m, kind=kinds)
    bonds = BondSet.from_sheet(b, tess, els.body_ids, material, placement)
    model, state = b.finalize(device)
    phase = bonds.finalize(model, log_capacity=log_capacity, precision=precision)
    return SimpleNamespace(model=model, state=state, phase=phase, els=els, bonds=bonds, tess=tess, builder=b)


def row(n, material, placement="moment", kinds="dynamic", cell=1.0, thickness=1.0, **kw):
    """n cubes (cell × cell × thickness) in a row along x, from x = 0, centred on y = cell/2, z = 0;
    body k is cell k (Morton order of a single row is the x order)."""
    tess = square_sheet(n * cell, cell, thickness, cell, z_bottom=-0.5 * thickness)
    s = build(tess, material, placement, kinds, **kw)
    assert (s.els.body_ids == np.arange(n)).all()
    return s


def kinds_for(n, fixed=(), kinematic=()):
    k = ["dynamic"] * n
    for i in fixed:
        k[i] = "fixed"
    for i in kinematic:
        k[i] = "kinematic"
    return k


def simulator(s, extra=(), dt=None, dt_factor=0.5, use_graph=True, block_steps=50, **kw):
    return Simulator(s.model, s.state, dt=dt, dt_factor=dt_factor, phases=[s.phase, *extra], use_graph=use_graph,
                     block_steps=block_steps, reference_speed=kw.pop("reference_speed", 1.0), **kw)


def set_velocity(state, body, v):
    a = state.v.numpy()
    a[body] = v
    state.v.assign(a)


def omega_pair(s):
    """sqrt(k/m) of one cube link: the chain's natural frequency scale [rad/s]."""
    k = float(s.bonds.stiffness_normal[0])
    return math.sqrt(k / float(s.model.mass[0]))


def rigid_transform(state, rot: Rotation, shift, omega=(0.0, 0.0, 0.0), velocity=(0.0, 0.0, 0.0)):
    """Move the whole state rigidly: x -> R x + shift, q -> R q, and give it the rigid velocity
    field v = velocity + omega × x, w = omega (world)."""
    x = state.x.numpy()
    q = state.q.numpy()
    x2 = rot.apply(x) + np.asarray(shift)
    q2 = (rot * Rotation.from_quat(q)).as_quat()
    om = np.asarray(omega, float)
    state.x.assign(x2)
    state.q.assign(q2)
    state.v.assign(np.asarray(velocity, float) + np.cross(om, x2))
    state.w.assign(np.tile(om, (len(x2), 1)))


__all__ = ["AnchorPhase", "DragPhase", "bond_material", "build", "row", "kinds_for", "simulator", "set_velocity",
           "omega_pair", "rigid_transform", "report", "RHO", "YOUNG", "POISSON", "RADIUS", "SIGMA_T"]


def report(test: str, **values) -> None:
    """Record measured errors: appended as JSON lines to $DPDEM_TEST_REPORT when it is set."""
    import json

    path = os.environ.get("DPDEM_TEST_REPORT")
    if path:
        with open(path, "a") as fh:
            fh.write(json.dumps({"test": test, **{k: float(v) for k, v in values.items()}}) + "\n")
