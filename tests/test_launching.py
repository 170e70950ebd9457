"""Looping launches (dpdem_warp.launching): the blocks an SM holds for a kernel's register count,
against the CUDA occupancy rules for sm_80/sm_90 (256-thread blocks, registers allocated per warp
in units of 256, 65,536 per SM, at most 8 such blocks per SM for 2,048 threads), and on CUDA the
thread count of a real kernel's looping launch."""
import pytest
import warp as wp

from dpdem_warp.kernels.contact import edge_contact_forces, vertex_contact_forces
from dpdem_warp.launching import BLOCK, blocks_per_sm, loop_workers, resident_threads


@pytest.mark.parametrize("registers, blocks", [
    (242, 1),  # the edge force kernel: 248 × 256 = 63,488 registers a block, one fits
    (162, 1),  # the vertex force kernel: 168 × 256 = 43,008, two would need 86,016
    (128, 2),  # exactly two
    (88, 2),   # 22,528 a block: three need 67,584
    (64, 4),   # the capped count kernel
    (56, 4),   # 14,336 a block: 4.57 fit
    (33, 6),   # rounded up to 40: 10,240 a block, 6.4 fit
    (32, 8),   # exactly eight
    (16, 8),   # the register file holds 16, the 2,048 threads of an SM 8
])
def test_blocks_per_sm_follow_the_occupancy_rules(registers, blocks):
    assert blocks_per_sm(registers) == blocks


def test_resident_threads_of_a_kernel(device):
    if not wp.get_device(device).is_cuda:
        assert resident_threads(edge_contact_forces, device) is None  # the CPU keeps its one thread
        return
    d = wp.get_device(device)
    for kernel in (vertex_contact_forces, edge_contact_forces):
        regs = wp.get_cuda_kernel_properties(kernel, d)["register_count"]
        n = resident_threads(kernel, d)
        assert n == blocks_per_sm(regs) * BLOCK * d.sm_count
        assert d.sm_count * BLOCK <= n <= loop_workers(d)
