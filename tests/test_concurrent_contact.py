"""The contact phase on two streams (collision.CollisionPipeline.contact, CUDA): the vertex family
beside the edge family gives the forces, torques and per-pair stiffness sums of the same pass on
one stream. A dependency left out (the vertex forces before the reserve pass zeroed the stiffness
sums, the screen before its queue was emptied) changes them by whole contributions."""
import os
import sys

import numpy as np
import pytest
import warp as wp

sys.path.insert(0, os.path.dirname(__file__))
from test_contact_list import after_contact_pass, falling_pour  # noqa: E402


def test_two_streams_give_the_one_stream_forces(device):
    if not wp.get_device(device).is_cuda:
        pytest.skip("one stream on the CPU")
    sim = falling_pour(device)
    c = sim.collision
    assert c.vertex_stream is not None
    sim.run(int(0.25 / sim.dt))  # grains landing on the lower layers: both families loaded

    def outputs():
        h = c.hist[c.parity]  # the side the pass wrote
        return sim.state.f.numpy().copy(), sim.state.t.numpy().copy(), h.stiff.numpy().copy(), int(h.used.numpy()[2])

    side = c.vertex_stream
    runs = []
    for stream in (side, None, side):
        c.vertex_stream = stream
        c.list_due.fill_(1)  # the pass makes its list too (the listing is restored after)
        runs.append(after_contact_pass(sim, outputs))
    c.vertex_stream = side
    (f2, t2, k2, n2), (f1, t1, k1, n1), (f3, t3, k3, n3) = runs
    scale_f, scale_t, scale_k = np.abs(f1).max(), np.abs(t1).max(), np.abs(k1).max()
    assert scale_f > 1.0 and n1 > 100  # loaded contacts, screened entries: not a vacuous comparison
    # the same sub-contact terms summed by atomics in another order (~1e-16 relative each); a term
    # lost or counted twice moves a body's force by a whole contact force (> 1e-3 of the largest)
    for f, t, k, n in ((f2, t2, k2, n2), (f3, t3, k3, n3)):
        assert n == n1
        np.testing.assert_allclose(f, f1, rtol=0, atol=1e-9 * scale_f)
        np.testing.assert_allclose(t, t1, rtol=0, atol=1e-9 * scale_t)
        np.testing.assert_allclose(k, k1, rtol=0, atol=1e-9 * scale_k)
