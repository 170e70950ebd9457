"""Launches of looping kernels: a fixed number of threads that each take every workers-th item of
a list, so a launch does not depend on a count held on the device (capturable in a CUDA graph)."""
from __future__ import annotations

import functools

import warp as wp

BLOCK = 256  # threads per block of every launch (Warp's default block_dim)
REGISTERS_PER_SM = 65536  # register file of an SM, in 32-bit registers (sm_50 to sm_120)
REGISTER_UNIT = 8  # registers per thread are allocated in multiples of 8 (256 per warp)


def loop_workers(device, items: int | None = None) -> int:
    """Threads of a looping launch. On a GPU: `items` (one thread per item, for a count the host
    knows), else eight 256-thread blocks per SM, enough to fill it whatever the count on the
    device (resident_threads then caps it per kernel). One thread on the CPU, where every thread
    of a launch copies the kernel's struct arguments (~70 ns each)."""
    d = wp.get_device(device)
    if not d.is_cuda:
        return 1
    return max(1, int(items)) if items is not None else 8 * d.sm_count * BLOCK


@functools.lru_cache(maxsize=None)
def _resident_threads(kernel, device_alias: str) -> int:
    d = wp.get_device(device_alias)
    regs = wp.get_cuda_kernel_properties(kernel, d)["register_count"]
    warp_regs = -(-max(regs, 1) // REGISTER_UNIT) * REGISTER_UNIT * 32
    blocks = max(1, REGISTERS_PER_SM // (warp_regs * (BLOCK // 32)))
    return blocks * BLOCK * d.sm_count


def resident_threads(kernel, device) -> int | None:
    """Threads of `kernel` that a CUDA device runs at once in 256-thread blocks, as its register
    use allows (None on the CPU): a looping launch of more threads only adds waves of blocks
    that find their list done. Those waves cost: at 1e4 bodies the force kernels (242 and 162
    registers: one block per SM) ran 8 waves, 7 of them empty (see docs/model-notes.md,
    fourteenth session)."""
    d = wp.get_device(device)
    if not d.is_cuda:
        return None
    return _resident_threads(kernel, d.alias)


def launch_loop(kernel, capacity: int, args: list, device, workers: int) -> None:
    """Launch a looping kernel over at most `capacity` items: min(capacity, workers) threads, the
    thread count passed as the kernel's last argument."""
    w = max(1, min(int(capacity), workers))
    wp.launch(kernel, w, [*args, w], device=device)
