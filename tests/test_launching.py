"""Looping launches (dpdem_warp.launching): the shape of one wave for a kernel's register count,
against the CUDA occupancy rules for sm_80/sm_90 (registers allocated per warp in units of 256,
65,536 per SM, at most 64 warps and 32 blocks per SM; blocks of 256 or 128 threads), and on CUDA
the wave of a real kernel's looping launch."""
import pytest
import warp as wp

from dpdem_warp.kernels.contact import edge_contact_forces, vertex_contact_forces
from dpdem_warp.launching import BLOCK, WARPS_PER_SM, Wave, spread, spread_shape, wave, wave_shape


@pytest.mark.parametrize("registers, shape", [
    (238, (256, 1)),  # the edge force kernel: 240 × 32 = 7,680 registers a warp, 8 warps fit
    (160, (128, 3)),  # the vertex force kernel: 12 warps fit, 256-thread blocks hold only 8 of them
    (128, (256, 2)),  # exactly 16 warps
    (88, (128, 5)),   # 23 warps fit: 256-thread blocks hold 16, 128-thread ones 20
    (64, (256, 4)),   # the capped count kernel: 32 warps
    (56, (128, 9)),   # 36 warps: four 256-thread blocks hold 32
    (33, (256, 6)),   # rounded up to 40: 51 warps fit, both sizes hold 48, the larger block wins
    (32, (256, 8)),   # exactly 64 warps
    (16, (256, 8)),   # the register file holds 128 warps, an SM 64
])
def test_wave_shape_follows_the_occupancy_rules(registers, shape):
    assert wave_shape(registers) == shape


def test_wave_of_a_kernel(device):
    if not wp.get_device(device).is_cuda:
        assert wave(edge_contact_forces, device) == (1, BLOCK)  # the CPU keeps its one thread
        return
    d = wp.get_device(device)
    for kernel in (vertex_contact_forces, edge_contact_forces):
        regs = wp.get_cuda_kernel_properties(kernel, d)["register_count"]
        w = wave(kernel, d)
        block, blocks = wave_shape(regs)
        assert w == (block * blocks * d.sm_count, block)
        assert d.sm_count * 128 <= w.threads <= d.sm_count * WARPS_PER_SM * 32


@pytest.mark.parametrize("items, sms, block", [
    (10_005, 132, 64),       # the 1e4 pile on an H100: 157 blocks of 64; 128 would fill 79 SMs
    (100_005, 132, 256),     # 391 blocks of 256: every SM has work already
    (33_792, 132, 256),      # exactly one 256-thread block per SM
    (33_536, 132, 128),      # 131 blocks of 256 leave an SM idle; 262 of 128
    (100, 132, 64),          # too few for any: the smallest block
])
def test_spread_shape_gives_every_sm_a_block(items, sms, block):
    assert spread_shape(items, sms) == block


def test_spread_keeps_the_cpu_launch():
    assert spread("cpu", 10_005) == Wave(1, BLOCK)  # one thread looping, Warp's default block, as before
