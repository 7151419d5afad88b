"""Process-wide malloc tuning for XLA's CPU runtime, switched on by the programs, never by the library.

XLA's CPU runtime allocates each call's temporary buffers (several frames' worth for the extractor,
megabytes each) with malloc, which by default maps every block above a dynamic threshold fresh from the
kernel and returns it on free: each call then faults its pages in again (about 2,700 minor faults and
6-7 ms of system time per 1024 x 768 frame in :func:`mvdt_jax.extract.extract_batch` on the
development machine, for 10 ms of work). With mmap up to 32 MiB off and 256 MiB of freed heap kept, a
repeated call reuses its memory (0 faults, about half the wall time; ``resource.getrusage`` before and
after 20 calls; ``experiments/extract_bench.py`` reports which setting it ran with).

It changes the whole process (every allocation, any other library's too), so, like the persistent
compilation cache (:mod:`mvdt_jax.compile_cache`), the entry points turn it on (the CLI, the frame
experiments, the benchmarks) and a program that embeds the library calls :func:`keep_freed_memory`
itself if it wants the speed. ``MVDT_JAX_KEEP_MALLOC=0`` leaves malloc alone.
"""

from __future__ import annotations

import ctypes
import functools
import os
import sys

KEEP_BYTES = 256 << 20  # freed heap memory glibc keeps for the next call
MMAP_THRESHOLD_BYTES = 32 << 20  # blocks up to this size come from the heap, not a fresh mapping


@functools.lru_cache(maxsize=1)
def keep_freed_memory() -> bool:
    """Ask glibc to serve large temporaries from its heap and keep them between calls (module
    docstring). Done once per process; returns whether it was set (``False`` off Linux/glibc or with
    ``MVDT_JAX_KEEP_MALLOC=0``)."""
    if os.environ.get("MVDT_JAX_KEEP_MALLOC", "1") == "0" or not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
        m_trim_threshold, m_mmap_threshold = -1, -3  # glibc's mallopt parameters
        return bool(libc.mallopt(m_mmap_threshold, MMAP_THRESHOLD_BYTES)) and bool(
            libc.mallopt(m_trim_threshold, KEEP_BYTES))
    except (OSError, AttributeError):  # not glibc (musl, another libc): nothing to tune
        return False
