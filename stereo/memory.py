"""Allocator settings for data loading.

Each decoded image, disparity map and crop is a fresh 0.5-2 MB array; glibc serves such sizes from new mmap
pages by default, paying a page fault per 4 KiB on every sample. Raising the mmap and trim thresholds keeps freed
memory for reuse, which makes the training loader measurably faster (benchmarks/loader.py).
"""
from __future__ import annotations

import ctypes

M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3


def keep_freed_memory() -> bool:
    """Tell glibc to keep freed memory (mmap threshold 64 MiB, trim threshold 256 MiB); False where not glibc.

    Equivalent to MALLOC_MMAP_THRESHOLD_=67108864 MALLOC_TRIM_THRESHOLD_=268435456 in the environment."""
    try:
        libc = ctypes.CDLL("libc.so.6")
        return bool(libc.mallopt(M_MMAP_THRESHOLD, 64 << 20)) and bool(libc.mallopt(M_TRIM_THRESHOLD, 256 << 20))
    except (OSError, AttributeError):
        return False


def init_loader_worker(worker_id: int) -> None:
    """`worker_init_fn` of the training DataLoader."""
    keep_freed_memory()
