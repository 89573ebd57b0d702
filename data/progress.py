"""A minimal tqdm-like progress bar on stderr (no tqdm is installed).

Usage::

    for item in progress(items, desc="render"):
        ...
    bar = progress(range(n), desc="train", total=n)
    for step in bar:
        bar.set_postfix(loss="0.123")

On a terminal the bar redraws one line (``\\r``) at most every ``min_interval`` seconds; when
stderr is not a terminal (CI logs, ``nohup``) it writes a full line at most every 30 s and one at
the end, so logs stay short.
"""
from __future__ import annotations

import sys
import time
from typing import Iterable, Iterator, TextIO

__all__ = ["progress"]


def _clock(seconds: float) -> str:
    seconds = int(max(seconds, 0))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


class progress:  # noqa: N801 - named like the tqdm iterator it stands in for
    """Iterate over ``iterable`` while showing count, percentage, rate and ETA.

    Args:
        iterable: what to iterate over; may be None when only ``update`` is used.
        desc: a label printed before the bar.
        total: the number of items; defaults to ``len(iterable)`` when it has one.
        disable: show nothing (for non-main ranks or ``progress=False``).
        stream: where to print; defaults to ``sys.stderr`` at the time of creation.
        min_interval: least seconds between two redraws on a terminal.
        width: characters of the bar itself.
    """

    def __init__(
        self,
        iterable: Iterable | None = None,
        desc: str = "",
        total: int | None = None,
        disable: bool = False,
        stream: TextIO | None = None,
        min_interval: float = 0.2,
        width: int = 24,
    ):
        self.iterable = iterable
        self.desc = desc
        if total is None and iterable is not None and hasattr(iterable, "__len__"):
            total = len(iterable)
        self.total = total
        self.disable = disable
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.min_interval = min_interval if self.tty else 30.0
        self.width = width
        self.n = 0
        self.postfix = ""
        self.start = time.monotonic()
        self._last = -float("inf")
        self._closed = False

    def __len__(self) -> int:
        if self.total is None:
            raise TypeError("progress bar without a total has no length")
        return self.total

    def __iter__(self) -> Iterator:
        if self.iterable is None:
            raise TypeError("progress(None) cannot be iterated; call update() instead")
        try:
            for item in self.iterable:
                yield item
                self.update(1)
        finally:
            self.close()

    def __enter__(self) -> "progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def update(self, n: int = 1) -> None:
        """Count ``n`` more items done and redraw if it is time."""
        self.n += n
        now = time.monotonic()
        if not self.disable and now - self._last >= self.min_interval:
            self._last = now
            self._draw(now, final=False)

    def set_postfix(self, **values) -> None:
        """Show ``key=value`` pairs after the bar (drawn with the next update)."""
        self.postfix = ", ".join(f"{k}={v}" for k, v in values.items())

    def close(self) -> None:
        """Draw the final state once and end the line."""
        if self._closed:
            return
        self._closed = True
        if not self.disable:
            self._draw(time.monotonic(), final=True)

    def line(self, now: float | None = None) -> str:
        """The text of the bar: ``desc: 42%|#####     | 21/50 [00:03<00:04, 6.5 it/s, postfix]``."""
        now = time.monotonic() if now is None else now
        elapsed = now - self.start
        rate = self.n / elapsed if elapsed > 0 else 0.0
        head = f"{self.desc}: " if self.desc else ""
        if self.total:
            frac = min(self.n / self.total, 1.0)
            fill = int(round(frac * self.width))
            eta = (self.total - self.n) / rate if rate > 0 else float("nan")
            eta_s = _clock(eta) if eta == eta else "?"
            body = (f"{100 * frac:3.0f}%|{'#' * fill}{' ' * (self.width - fill)}| {self.n}/{self.total} "
                    f"[{_clock(elapsed)}<{eta_s}, {rate:.2f} it/s")
        else:
            body = f"{self.n} [{_clock(elapsed)}, {rate:.2f} it/s"
        tail = f", {self.postfix}]" if self.postfix else "]"
        return head + body + tail

    def _draw(self, now: float, final: bool) -> None:
        text = self.line(now)
        if self.tty:
            self.stream.write("\r" + text + ("\n" if final else ""))
        else:
            self.stream.write(text + "\n")
        self.stream.flush()
