"""Launches of looping kernels: a fixed number of threads that each take every workers-th item of
a list, so a launch does not depend on a count held on the device (capturable in a CUDA graph)."""
from __future__ import annotations

import warp as wp


def loop_workers(device) -> int:
    """Threads of a looping launch: eight 256-thread blocks per SM fill a GPU; one thread on the
    CPU, where every thread of a launch copies the kernel's struct arguments (~70 ns each)."""
    d = wp.get_device(device)
    return 8 * d.sm_count * 256 if d.is_cuda else 1


def launch_loop(kernel, capacity: int, args: list, device, workers: int, block_dim: int = 256) -> None:
    """Launch a looping kernel over at most `capacity` items: min(capacity, workers) threads, the
    thread count passed as the kernel's last argument; block_dim: CUDA threads per block."""
    w = max(1, min(int(capacity), workers))
    wp.launch(kernel, w, [*args, w], device=device, block_dim=block_dim)
