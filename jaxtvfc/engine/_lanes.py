"""Lane counts: how many vector lanes a chunk's kernel runs, padding included.

The scalarized kernel keeps every element as its own ``(m,)`` vector; the lane count ``m`` of a
chunk is chosen here and nowhere else (:func:`chunk_width` for a run's chunks,
:func:`twin_width` for the attacked lanes plus the twin's, :func:`stride_friendly` the rule both
use). The padding lanes repeat the last real one and are never read back, so they change no
number (tested).
"""

from __future__ import annotations

__all__ = ["balanced_chunk", "chunk_width", "stride_friendly", "twin_width"]


def stride_friendly(n: int, twos: int) -> int:
    """The smallest ``m >= n`` that is a multiple of 8 with at most ``twos`` factors of 2
    (``n`` itself below 64): the lane count of the scalarized kernel's vectors.

    The scalarized step keeps every element as its own ``(m,)`` vector. Measured on this
    machine's 2-core EPYC (float64, 200 steps, 2 devices; agent-steps/s):

    * ``m`` a multiple of a large power of two: the vectors all start at one offset modulo the
      4 KiB period of the L1 cache's sets, and a fused loop over twenty of them (8 ways per set)
      evicts its own lines: 1.89e7 against 3.33e7 (common noise, no twin, 8,192 against 8,256
      lanes per device), 5.28e6 against 9.06e6 (independent noise, its twin per variant: 16,384
      against 16,400 lanes per device);
    * ``m`` not a multiple of 8 (whole 64-byte lines of float64): 3.9e6 against 3.2e7 (common
      noise with the twin lanes, 8,199 against 8,200 variants per device).

    A few padding lanes (under 0.2 % of a large chunk) avoid both.
    """
    if n < 64:
        return n
    m = -(-n // 8) * 8
    while m % (2 ** (twos + 1)) == 0:
        m += 8
    return m


def balanced_chunk(batch: int, size: int) -> int:
    """Variants per compiled call when ``batch`` variants run in calls of at most ``size``: as
    many calls as ``size`` needs, of equal size, so the last one is not mostly padding
    (``ceil(batch / ceil(batch / size))``; every call runs one compiled kernel either way).

    Measured (``docs/bench.md``, "Round 4, third pass"): the swarm kernel at N = 10,000 runs at
    most 51 variants per call (:func:`jaxtvfc.engine._choice.swarm_lanes`), so 64 variants ran as
    two calls of 51 lanes (102 lanes of work, 63 % of it real): 7.04e6 agent-steps/s against
    1.08e7 for two calls of 32 lanes, one process side by side, the same summaries bit for bit.
    """
    size = max(1, min(int(size), int(batch)))
    calls = -(-int(batch) // size)
    return -(-int(batch) // calls)


def chunk_width(chunk: int, n_devices: int) -> int:
    """The variants one compiled call runs for chunks of ``chunk`` over ``n_devices`` devices.

    A multiple of the device count, at least 2 variants per device (with a batch axis of size 1
    XLA drops the axis and one summary rounds differently in the last bit, measured: the padding
    keeps a variant's numbers the same for every chunk size), each device's share padded so that
    the kernel's vectors do not alias in the cache (:func:`stride_friendly`).
    """
    return stride_friendly(max(2, -(-chunk // n_devices)), 3) * n_devices


def twin_width(batch: int, groups: int) -> tuple[int, int]:
    """``(pad, width)`` of the scalarized step's vectors holding ``batch`` attacked lanes and the
    twin's ``groups`` lanes: ``width = batch + groups + pad`` (:func:`stride_friendly`)."""
    pad = stride_friendly(batch + groups, 4) - batch - groups
    return pad, batch + groups + pad
