"""Device-side model (static) and state (per step), struct-of-arrays Warp arrays. SI units.

Frames: positions and velocities in the world frame (z up); ``q`` maps body to world; shape data
and principal inertias are in the body frame (origin at the COM, principal axes).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import warp as wp

from .kernels.contact import Bodies, ContactLaw
from .kernels.geometry import ShapeGeometry

BODY_KINDS = {"dynamic": 0, "fixed": 1, "kinematic": 2}


@dataclass
class State:
    """Per-step body state (world frame)."""

    x: wp.array  # (N,) vec3d centre of mass [m]
    q: wp.array  # (N,) quatd body -> world, memory order x, y, z, w
    v: wp.array  # (N,) vec3d linear velocity [m/s]
    w: wp.array  # (N,) vec3d angular velocity [rad/s]
    f: wp.array  # (N,) vec3d force of the last step [N]
    t: wp.array  # (N,) vec3d torque about the COM of the last step [N m]

    def numpy(self) -> dict[str, np.ndarray]:
        """Copy the state to the host (a device sync)."""
        return {k: getattr(self, k).numpy() for k in ("x", "q", "v", "w", "f", "t")}


@dataclass
class Model:
    """Static description of a scene on one device."""

    device: str
    geometry: ShapeGeometry
    shapes: list  # host ConvexShape per shape index
    body_shape: wp.array  # (N,) int32
    body_material: wp.array  # (N,) int32
    body_flags: wp.array  # (N,) int32: 0 dynamic, 1 fixed, 2 kinematic
    mass: np.ndarray  # (N,) [kg] (host copy)
    inv_mass: wp.array  # (N,) float64 [1/kg], 0 for fixed and kinematic bodies
    inertia: wp.array  # (N,) vec3d principal moments [kg m^2], body frame
    inertia_host: np.ndarray
    body_names: list
    body_kind: np.ndarray  # (N,) int host copy of the flags
    body_shape_host: np.ndarray
    materials: object  # MaterialTable
    gravity: tuple
    bounds: np.ndarray  # (N,) bounding radius of each body's dilated solid [m]
    extras: dict = field(default_factory=dict)  # phases added by other modules (bonds, ...)

    @property
    def n_bodies(self) -> int:
        return len(self.mass)

    def body_arrays(self, state: State) -> Bodies:
        b = Bodies()
        b.x, b.q, b.v, b.w, b.f, b.t = state.x, state.q, state.v, state.w, state.f, state.t
        b.shape, b.material, b.inv_mass, b.flags = self.body_shape, self.body_material, self.inv_mass, self.body_flags
        return b

    def contact_law(self, dt: float, calibration_speed: float, blend: float) -> ContactLaw:
        tables = self.materials.contact_tables(calibration_speed)
        law = ContactLaw()
        law.n_mat = len(self.materials.materials)
        for k, v in tables.items():
            setattr(law, k, wp.array(v, dtype=wp.float64, device=self.device))
        law.dt = dt
        law.blend = blend
        return law
