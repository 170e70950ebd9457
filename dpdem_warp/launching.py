"""Launches of looping kernels: a fixed number of threads that each take every workers-th item of
a list, so a launch does not depend on a count held on the device (capturable in a CUDA graph)."""
from __future__ import annotations

import warp as wp


def loop_workers(device, items: int | None = None) -> int:
    """Threads of a looping launch. On a GPU: `items` (one thread per item, for a count the host
    knows), else eight 256-thread blocks per SM, enough to fill it whatever the count on the
    device. One thread on the CPU, where every thread of a launch copies the kernel's struct
    arguments (~70 ns each)."""
    d = wp.get_device(device)
    if not d.is_cuda:
        return 1
    return max(1, int(items)) if items is not None else 8 * d.sm_count * 256


def launch_loop(kernel, capacity: int, args: list, device, workers: int) -> None:
    """Launch a looping kernel over at most `capacity` items: min(capacity, workers) threads, the
    thread count passed as the kernel's last argument."""
    w = max(1, min(int(capacity), workers))
    wp.launch(kernel, w, [*args, w], device=device)
