"""geometry.unit, which replaces wp.normalize and vector-by-scalar divisions in the contact kernels
(a reciprocal and products: a float64 division with a zero numerator takes a slow path on a GPU),
against numpy's float64 normalisation."""
import numpy as np
import warp as wp

from dpdem_warp.kernels.geometry import unit


@wp.kernel
def _units(v: wp.array(dtype=wp.vec3d), out: wp.array(dtype=wp.vec3d)):
    i = wp.tid()
    out[i] = unit(v[i])


def test_unit_matches_a_float64_normalisation(device):
    rng = np.random.default_rng(3)
    v = np.concatenate([rng.normal(size=(500, 3)) * 10.0 ** rng.uniform(-8, 8, (500, 1)),
                        [[0.0, 0.0, 0.0], [0.0, 0.1, 0.0], [0.0, 0.0, -3.0], [1e-150, 0.0, 0.0]]])
    va = wp.array(v, dtype=wp.vec3d, device=device)
    out = wp.zeros_like(va)
    wp.launch(_units, len(v), [va, out], device=device)
    u = out.numpy()
    norm = np.linalg.norm(v, axis=1)
    ref = np.where(norm[:, None] > 0.0, v / np.where(norm > 0.0, norm, 1.0)[:, None], 0.0)
    # a reciprocal then a product: at most a few units in the last place off v / |v|
    assert np.max(np.abs(u - ref)) < 4e-16
    assert np.array_equal(u[-4], [0.0, 0.0, 0.0]) and np.array_equal(u[-3], [0.0, 1.0, 0.0])
    assert np.array_equal(u[-2], [0.0, 0.0, -1.0]) and np.array_equal(u[-1], [1.0, 0.0, 0.0])
