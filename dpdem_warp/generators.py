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
    ids = []
    for k in range(count):
        iz, rem = divmod(k, nx * ny)
        iy, ix = divmod(rem, nx)
        c = np.array([(ix - 0.5 * (nx - 1)) * a, (iy - 0.5 * (ny - 1)) * a, base_height + r_max + iz * a])
        c[:2] += rng.uniform(-0.05, 0.05, 2) * a
        s = shapes[rng.integers(len(shapes))]
        q = Rotation.random(random_state=rng).as_quat()
        v = rng.normal(0.0, speed / np.sqrt(3), 3)
        w = rng.normal(0.0, speed / r_max / np.sqrt(3), 3)
        # place the COM at c: the shape's frame goes where its COM lands at c
        r = Rotation.from_quat(q).as_matrix()
        ids.append(builder.add_body(s, material, position=c - r @ s.com, orientation=q, velocity=v,
                                    angular_velocity=w, name=f"grain_{k}"))
    return ids
