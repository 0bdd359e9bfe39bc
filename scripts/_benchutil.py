"""Small helpers shared by the benchmark scripts: best-of timing, RSS peak sampling, matmul reference."""
from __future__ import annotations

import os
import threading
import time
from typing import Callable

import torch


def best_time(fn: Callable[[], object], repeats: int = 3) -> float:
    """Best wall time of ``repeats`` calls, in seconds (the result of each call is dropped)."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - t0)
        del result
    return best


def rss_bytes() -> int:
    """Resident set size of this process, from /proc (Linux)."""
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def available_bytes() -> int:
    with open("/proc/meminfo") as fh:
        for line in fh:
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    return 8 << 30


class PeakSampler:
    """Context manager sampling ``read()`` (bytes) every ``interval`` s on a thread.

    ``.peak`` is the highest value seen and ``.start`` the value on entry; subclasses set ``read``.
    """

    interval = 0.002

    def read(self) -> int:  # pragma: no cover - overridden
        raise NotImplementedError

    def __enter__(self) -> "PeakSampler":
        self.start = self.peak = self.read()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, self.read())
            time.sleep(self.interval)

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, self.read())


class PeakRSS(PeakSampler):
    """``.peak``: the highest resident set size seen, in bytes (sampled every 2 ms)."""

    def read(self) -> int:
        return rss_bytes()


def matmul_rate(n: int = 4096, repeats: int = 3) -> float:
    """Multiply–accumulates per second of a float32 ``n × n`` matmul, timed now (the same-run reference)."""
    a = torch.randn(n, n)
    b = torch.randn(n, n)
    a @ b
    return n**3 / best_time(lambda: a @ b, repeats)


class MatmulReference:
    """A float32 ``n × n`` matmul kept ready, to time next to each measurement on a shared machine.

    ``rate()`` times one product now (multiply–accumulates per second); ``best`` is the fastest
    seen, the conservative reference for ratios measured in the same run.
    """

    def __init__(self, n: int = 4096) -> None:
        self.n = n
        self.a = torch.randn(n, n)
        self.b = torch.randn(n, n)
        self.a @ self.b  # warm-up
        self.best = 0.0

    def rate(self) -> float:
        r = self.n**3 / best_time(lambda: self.a @ self.b, 1)
        self.best = max(self.best, r)
        return r


def interleaved_best(runs: dict, repeats: int) -> dict:
    """Best wall time of each callable in ``runs`` over ``repeats`` rounds that call them in turn.

    Interleaving makes a slow spell of a shared machine hit every candidate alike.
    """
    best = {key: float("inf") for key in runs}
    for _ in range(repeats):
        for key, run in runs.items():
            best[key] = min(best[key], best_time(run, 1))
    return best
