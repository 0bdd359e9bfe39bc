"""A run's log: one-line messages, progress bars and step timings."""
from __future__ import annotations

import sys
import time
from typing import Any

__all__ = ["Timer", "progress", "say"]


def say(message: str, quiet: bool = False) -> None:
    """Print one line of a run's log to stdout, unless ``quiet``."""
    if not quiet:
        print(message, flush=True)


class Timer:
    """Wall-clock times of named steps, in order."""

    def __init__(self) -> None:
        self.steps: dict[str, float] = {}

    def __call__(self, name: str) -> "_Step":
        return _Step(self, name)

    def table(self) -> str:
        """The steps and their seconds, one indented line each in the order they first ran, then the total."""
        width = max((len(k) for k in self.steps), default=4)
        lines = [f"  {k:<{width}}  {v:8.3f} s" for k, v in self.steps.items()]
        lines.append(f"  {'total':<{width}}  {sum(self.steps.values()):8.3f} s")
        return "\n".join(lines)


class _Step:
    def __init__(self, timer: Timer, name: str) -> None:
        self.timer, self.name = timer, name

    def __enter__(self) -> "_Step":
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.timer.steps[self.name] = self.timer.steps.get(self.name, 0.0) + time.perf_counter() - self.t0


def progress(iterable: Any, quiet: bool, desc: str, **kw: Any) -> Any:
    """``iterable`` with a tqdm progress bar on stderr, shown only on a terminal and when not ``quiet``."""
    from tqdm import tqdm

    return tqdm(iterable, desc=desc, disable=quiet or not sys.stderr.isatty(), file=sys.stderr, leave=False, **kw)
