"""The machine's speed, so that seconds measured on one machine can be read on another.

Every timed figure in the project (``reproduce``'s REPORT, the benchmarks, the modern
comparison) stands beside the float32 matrix-multiply peak measured in the same run, and is
also given at :data:`REFERENCE_PEAK_GFLOPS`, the peak of the two-core reference machine the
time targets name: ``seconds x peak / 344`` (:func:`at_reference`). Machines differ by about
2x in speed and a loaded machine by more; the ratio is what carries over.
"""
from __future__ import annotations

import time

import torch

from . import config

REFERENCE_PEAK_GFLOPS = 344.0   # float32 matmul peak (GFLOP/s) of the reference machine's two cores
PEAK_N = 2048                   # matmul side of the peak measurement (float32)
PEAK_SECONDS = 1.0              # how long one peak measurement multiplies


def matmul_peak_gflops(n: int = PEAK_N, seconds: float = PEAK_SECONDS, device=None) -> float:
    """The float32 matrix-multiply rate (GFLOP/s): ``n x n`` products on ``device`` (default
    :func:`bnsae.config.device`) with torch's threads, repeated for about ``seconds`` after one
    warm-up, the best of the timed pairs (``2 n^3`` flops a product)."""
    dev = torch.device(device) if device is not None else config.device()
    g = torch.Generator().manual_seed(0)
    a, b = (torch.rand(n, n, generator=g).to(dev) for _ in range(2))
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    torch.mm(a, b)
    sync()
    best, t_end = 0.0, time.perf_counter() + seconds
    while time.perf_counter() < t_end:
        t = time.perf_counter()
        for _ in range(2):
            torch.mm(a, b)
        sync()
        best = max(best, 2 * 2 * n ** 3 / (time.perf_counter() - t) / 1e9)
    return float(best)


def at_reference(seconds: float, peak: float) -> float:
    """``seconds`` measured at a matmul peak of ``peak`` GFLOP/s, expressed on the reference
    machine (:data:`REFERENCE_PEAK_GFLOPS`)."""
    return float(seconds) * float(peak) / REFERENCE_PEAK_GFLOPS
