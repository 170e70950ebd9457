"""Launches of looping kernels: a fixed number of threads that each take every workers-th item of
a list, so a launch does not depend on a count held on the device (capturable in a CUDA graph)."""
from __future__ import annotations

import functools
from typing import NamedTuple

import warp as wp

BLOCK = 256  # threads per block of a launch whose shape no register count sets (Warp's default block_dim)
REGISTERS_PER_SM = 65536  # register file of an SM, in 32-bit registers (sm_50 to sm_120)
REGISTER_UNIT = 8  # registers per thread are allocated in multiples of 8 (256 per warp)
WARPS_PER_SM = 64  # resident warps of an SM at most (2,048 threads: sm_80, sm_90)
BLOCKS_PER_SM = 32  # resident blocks of an SM at most (sm_80, sm_90)
WAVE_BLOCKS = (256, 128)  # threads per block a one-wave launch may take, largest first (Warp compiles a
# module once per block size it is launched with: two sizes, two compiles)
SPREAD_BLOCKS = (256, 128, 64)  # threads per block a thread-per-item launch may take (spread)


def loop_workers(device, items: int) -> int:
    """Threads of a looping launch over a count the host knows: one per item on a GPU, one thread
    on the CPU, where every thread of a launch copies the kernel's struct arguments (~70 ns
    each). A count held on the device takes `wave` instead."""
    return max(1, int(items)) if wp.get_device(device).is_cuda else 1


def spread_shape(items: int, sms: int) -> int:
    """Threads per block of a thread-per-item launch over `items` on a GPU of `sms` SMs: the
    largest of SPREAD_BLOCKS that still gives every SM a block (the smallest if none does)."""
    for block in SPREAD_BLOCKS:
        if -(-max(1, int(items)) // block) >= sms:
            return block
    return SPREAD_BLOCKS[-1]


class Wave(NamedTuple):
    """One wave of a looping launch: `threads` in all, in blocks of `block`."""

    threads: int
    block: int


def spread(device, items: int) -> Wave:
    """The launch of a thread-per-item kernel over `items` (loop_workers), on a GPU in blocks of
    spread_shape, so that a small scene's per-body kernels (a long dependent chain per thread:
    the integration) run on all SMs with few warps each, not on a third of them with eight (1e4
    bodies in 256-thread blocks: 40 of the H100's 132 SMs); on the CPU one thread, BLOCK."""
    d = wp.get_device(device)
    return Wave(loop_workers(device, items), spread_shape(items, d.sm_count) if d.is_cuda else BLOCK)


def wave_shape(registers: int) -> tuple[int, int]:
    """(threads per block, blocks per SM) of one wave of a kernel using `registers` per thread:
    the most threads an SM holds at once (by its register file, allocated per warp, its 64 warps
    and its 32 blocks), in the largest block of WAVE_BLOCKS that reaches that many. 256-thread
    blocks alone waste what is left of the file: at 162 registers it holds 12 warps, as three
    128-thread blocks, but one 256-thread block (8 warps)."""
    warp_registers = -(-max(registers, 1) // REGISTER_UNIT) * REGISTER_UNIT * 32
    warps = min(WARPS_PER_SM, REGISTERS_PER_SM // warp_registers)
    shapes = [(block, min(BLOCKS_PER_SM, warps // (block // 32))) for block in WAVE_BLOCKS]
    return max(shapes, key=lambda s: s[0] * s[1])  # the first (largest block) of the most threads


@functools.lru_cache(maxsize=None)
def _wave(kernel, device_alias: str) -> Wave:
    d = wp.get_device(device_alias)
    block, blocks = wave_shape(wp.get_cuda_kernel_properties(kernel, d)["register_count"])
    return Wave(block * blocks * d.sm_count, block)


def wave(kernel, device) -> Wave:
    """The looping launch of `kernel` over a count held on the device. On a GPU as many threads
    as it runs at once for the kernel's register use, in blocks that fill the register file
    (wave_shape): more threads only add waves of blocks that find the list done (on the H100 a
    force kernel over an empty list took 4.2 µs launched with eight 256-thread blocks per SM and
    2.0 µs with one wave; docs/model-notes.md, fourteenth session). On the CPU one thread
    (loop_workers)."""
    d = wp.get_device(device)
    if not d.is_cuda:
        return Wave(1, BLOCK)
    return _wave(kernel, d.alias)


def launch_loop(kernel, capacity: int, args: list, device, workers: int, block: int = BLOCK) -> None:
    """Launch a looping kernel over at most `capacity` items: min(capacity, workers) threads in
    blocks of `block`, the thread count passed as the kernel's last argument."""
    w = max(1, min(int(capacity), workers))
    wp.launch(kernel, w, [*args, w], device=device, block_dim=block)
