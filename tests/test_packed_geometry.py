"""The packed ShapeGeometry (builder.pack_shapes) against the host shapes it packs: the per-edge
segments that the edge-pair count reads instead of edge_v and the two vertices."""
import numpy as np

from dpdem_warp import shapes
from dpdem_warp.builder import pack_shapes


def test_edge_segments_are_the_edges_ends(device):
    rng = np.random.default_rng(3)
    shp = [shapes.box((0.3, 0.2, 0.1), 0.01), shapes.regular_prism(6, 0.2, 0.15, 0.01),
           shapes.convex_hull(rng.normal(0.0, 0.2, (30, 3)), 0.005)]
    g = pack_shapes(shp, device)
    origin, delta = g.edge_origin.numpy(), g.edge_delta.numpy()
    start, count = g.edge_start.numpy(), g.edge_count.numpy()
    assert len(origin) == len(delta) == sum(len(s.edges) for s in shp)
    for k, s in enumerate(shp):
        assert count[k] == len(s.edges)
        ends = s.vertices[np.asarray(s.edges)]  # [edge, end, xyz]
        mine = slice(start[k], start[k] + count[k])
        # exact: the kernels' edge_vs_edge got these same float64 differences from the vertices
        # before (bit-identical states on the CPU), so any packing slip (shape offset, end order) shows
        np.testing.assert_array_equal(origin[mine], ends[:, 0])
        np.testing.assert_array_equal(delta[mine], ends[:, 1] - ends[:, 0])
