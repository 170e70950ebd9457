"""Scene generators that add many bodies to a ModelBuilder."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def pour(builder, shapes: list, material: int, count: int, inner_size, spacing: float | None = None,
         base_height: float = 0.2, speed: float = 0.5, seed: int = 0) -> list[int]:
    """Bodies of the given shapes on a jittered lattice inside a container whose floor top is z = 0
    and whose inner box is inner_size = (lx, ly, lz) centred on x = y = 0; random orientations and
    velocities of about `speed` [m/s]. The stack may rise above the walls. Returns body indices."""
    rng = np.random.default_rng(seed)
    r_max = max(s.bounding_radius for s in shapes)
    a = spacing or 2.2 * r_max
    lx, ly, _ = inner_size
    nx, ny = max(1, int((lx - 2 * r_max) // a) + 1), max(1, int((ly - 2 * r_max) // a) + 1)
    k = np.arange(count)
    iz, rem = np.divmod(k, nx * ny)
    iy, ix = np.divmod(rem, nx)
    c = np.stack([(ix - 0.5 * (nx - 1)) * a, (iy - 0.5 * (ny - 1)) * a, base_height + r_max + iz * a], axis=1)
    c[:, :2] += rng.uniform(-0.05, 0.05, (count, 2)) * a
    which = rng.integers(len(shapes), size=count)
    rot = Rotation.random(count, random_state=rng)
    v = rng.normal(0.0, speed / np.sqrt(3), (count, 3))
    w = rng.normal(0.0, speed / r_max / np.sqrt(3), (count, 3))
    # the shape's frame goes where its COM lands at c
    coms = np.array([s.com for s in shapes])[which]
    return list(builder.add_bodies(shapes, c - rot.apply(coms), material, orientation=rot.as_quat(),
                                   shape_index=which, velocities=v, angular_velocities=w, name_prefix="grain"))
