"""One progress display for every long loop: a tqdm bar on a terminal, plain lines elsewhere.

A bar redraws itself with carriage returns, which a log file or a CI console keeps as one long
line of every redraw. :func:`progress` gives the bar only where its stream (stderr) is a
terminal; anywhere else it prints one line each time another tenth of the work is done (and one
at the end), each a line of its own with the count, the elapsed time and an estimate of the rest.
Both take the same calls: iterate over it, or ``update(k)``, ``n = done`` with ``refresh()``, and
``close()``.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Iterator
from typing import IO, Any

STEPS = 10  # plain lines per run: one per tenth of the total


class Lines:
    """tqdm's calls, printed as a line per tenth of ``total`` on ``file`` (stderr)."""

    def __init__(
        self,
        iterable: Iterable[Any] | None = None,
        total: int | None = None,
        desc: str = "",
        unit: str = "it",
        file: IO[str] | None = None,
    ) -> None:
        if total is None and iterable is not None and hasattr(iterable, "__len__"):
            total = len(iterable)  # type: ignore[arg-type]
        self.iterable, self.total, self.desc, self.unit = iterable, total, desc, unit
        self.file = file
        self.n, self.shown, self.t0, self.closed = 0, 0, time.perf_counter(), False

    def __iter__(self) -> Iterator[Any]:
        assert self.iterable is not None, "Lines() without an iterable is updated, not iterated"
        for item in self.iterable:
            yield item
            self.update(1)
        self.close()

    def update(self, k: int = 1) -> None:
        self.n += k
        self.refresh()

    def refresh(self) -> None:
        """A line when ``n`` has reached another tenth of ``total`` (each ``n`` without one)."""
        if not self.total:
            step = self.n
        else:
            step = STEPS if self.n >= self.total else self.n * STEPS // self.total
        if step > self.shown:
            self.shown = step
            self._line()

    def _line(self) -> None:
        elapsed = time.perf_counter() - self.t0
        text = f"{self.desc}: {self.n}"
        if self.total:
            text += f"/{self.total} {self.unit} ({self.n / self.total:.0%}), {elapsed:.0f} s"
            if 0 < self.n < self.total:
                text += f", about {elapsed / self.n * (self.total - self.n):.0f} s left"
        else:
            text += f" {self.unit}, {elapsed:.0f} s"
        print(text, file=self.file or sys.stderr, flush=True)

    def close(self) -> None:
        self.closed = True


def progress(
    iterable: Iterable[Any] | None = None,
    total: int | None = None,
    desc: str = "",
    unit: str = "it",
    disable: bool = False,
    **bar: Any,
) -> Any:
    """A tqdm bar where stderr is a terminal, else :class:`Lines`; ``disable`` shows neither
    (the loop runs unchanged). ``bar`` goes to tqdm only (``leave``, ``mininterval``, ...)."""
    if not disable and sys.stderr.isatty():
        from tqdm import tqdm

        return tqdm(iterable, total=total, desc=desc, unit=unit, **bar)
    if disable:
        from tqdm import tqdm

        return tqdm(iterable, total=total, desc=desc, unit=unit, disable=True)
    return Lines(iterable, total, desc, unit)
