"""Launches of looping kernels: a fixed number of threads that each take every workers-th item of
a list, so a launch does not depend on a count held on the device (capturable in a CUDA graph)."""
from __future__ import annotations

import functools

import warp as wp

BLOCK = 256  # threads per block of every launch (Warp's default block_dim)
FILL_BLOCKS = 8  # blocks per SM of a looping launch over a count on the device (2,048 threads: sm_80, sm_90)
REGISTERS_PER_SM = 65536  # register file of an SM, in 32-bit registers (sm_50 to sm_120)
REGISTER_UNIT = 8  # registers per thread are allocated in multiples of 8 (256 per warp)


def loop_workers(device, items: int | None = None) -> int:
    """Threads of a looping launch. On a GPU: `items` (one thread per item, for a count the host
    knows), else FILL_BLOCKS 256-thread blocks per SM, enough to fill it whatever the count on
    the device (resident_threads caps that per kernel). One thread on the CPU, where every
    thread of a launch copies the kernel's struct arguments (~70 ns each)."""
    d = wp.get_device(device)
    if not d.is_cuda:
        return 1
    return max(1, int(items)) if items is not None else FILL_BLOCKS * d.sm_count * BLOCK


def blocks_per_sm(registers: int) -> int:
    """256-thread blocks of a kernel using `registers` per thread that one SM holds at once, by
    its register file, at most FILL_BLOCKS."""
    warp_registers = -(-max(registers, 1) // REGISTER_UNIT) * REGISTER_UNIT * 32
    return max(1, min(FILL_BLOCKS, REGISTERS_PER_SM // (warp_registers * (BLOCK // 32))))


@functools.lru_cache(maxsize=None)
def _resident_threads(kernel, device_alias: str) -> int:
    d = wp.get_device(device_alias)
    return blocks_per_sm(wp.get_cuda_kernel_properties(kernel, d)["register_count"]) * BLOCK * d.sm_count


def resident_threads(kernel, device) -> int | None:
    """Threads of a looping launch of `kernel` over a count held on a CUDA device: as many as
    the device runs at once for the kernel's register use (None on the CPU). More threads only
    add waves of blocks that find the list done: on the H100 a force kernel (one block per SM)
    over an empty list took 4.2 µs launched with eight blocks per SM and 2.0 µs with one wave,
    and the 1e6 pour 9.600 against 9.317 ms per step (docs/model-notes.md, fourteenth session)."""
    d = wp.get_device(device)
    if not d.is_cuda:
        return None
    return _resident_threads(kernel, d.alias)


def launch_loop(kernel, capacity: int, args: list, device, workers: int) -> None:
    """Launch a looping kernel over at most `capacity` items: min(capacity, workers) threads, the
    thread count passed as the kernel's last argument."""
    w = max(1, min(int(capacity), workers))
    wp.launch(kernel, w, [*args, w], device=device)
