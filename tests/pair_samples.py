"""Random pairs of shapes for the filter tests (test_planes_float32, test_filters_ahead): five
shapes (the pour's grains, a 1 m slab, a wall 10 times a grain) in one geometry, and pairs of them
from deep overlap to just apart, a quarter with exactly parallel edges."""
import os
import sys

import numpy as np
import warp as wp
from scipy.spatial.transform import Rotation

from dpdem_warp import shapes
from dpdem_warp.builder import ModelBuilder
from dpdem_warp.materials import Material

sys.path.insert(0, os.path.dirname(__file__))
from dem_scenes import mixed_kinds  # noqa: E402

MAX_EDGES = 32  # edges per shape, at most, of the shapes below


def unit(rng, n):
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def pair_test_shapes():
    """The shapes of the pair tests: the pour's grains, a 1 m slab and a wall 10 times a grain."""
    return mixed_kinds() + [shapes.box((1.0, 1.0, 0.2), 0.02), shapes.box((1.4, 0.2, 1.0), 0.01)]


def random_pairs(bounds, n, offset, rng):
    """n pairs of shapes (indices into bounds) about a point `offset` from the origin [m]: a quarter
    with equal orientations, the second body along a face axis (exactly parallel edges); the rest at
    random orientations; centres (0.35-1.05) × the sum of the two bounding radii apart, so from
    deep overlap to just apart."""
    k = len(bounds)
    sa, sb = rng.integers(0, k, n), rng.integers(0, k, n)
    qa = Rotation.random(n, random_state=rng).as_quat()
    qb = Rotation.random(n, random_state=rng).as_quat()
    direction = unit(rng, n)
    aligned = np.arange(n) % 4 == 0
    qb[aligned] = qa[aligned]
    axis = np.eye(3)[rng.integers(0, 3, aligned.sum())]
    direction[aligned] = Rotation.from_quat(qa[aligned]).apply(axis)
    xa = offset + rng.uniform(-0.5, 0.5, (n, 3))
    xb = xa + direction * ((bounds[sa] + bounds[sb]) * rng.uniform(0.35, 1.05, n))[:, None]
    return sa, sb, xa, qa, xb, qb


def pair_test_geometry(device):
    b = ModelBuilder()
    kinds = pair_test_shapes()
    for s in kinds:
        b.add_shape(s)
    b.add_material(Material("ice", 917.0, 1e7, 0.3))
    b.add_body(kinds[0], 0)
    model, _ = b.finalize(device)
    return model.geometry


def pair_arrays(pairs, device):
    """random_pairs' host arrays as the test kernels' device arrays (sa, sb, xa, qa, xb, qb)."""
    sa, sb, xa, qa, xb, qb = pairs
    return [wp.array(sa.astype(np.int32), dtype=wp.int32, device=device),
            wp.array(sb.astype(np.int32), dtype=wp.int32, device=device),
            wp.array(xa, dtype=wp.vec3d, device=device), wp.array(qa, dtype=wp.quatd, device=device),
            wp.array(xb, dtype=wp.vec3d, device=device), wp.array(qb, dtype=wp.quatd, device=device)]
