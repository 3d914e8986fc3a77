"""Progress reporting: algorithms take a ``progress`` callback, the CLI shows bars (tqdm).

An algorithm calls ``progress(done, total, message)``; ``None`` means silent. The CLI passes
:func:`bar` so anything that takes more than a second shows a bar on stderr.
"""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Callable, Iterable

ProgressFn = Callable[[int, int, str], None]


def silent(done: int, total: int, message: str = "") -> None:  # noqa: ARG001
    return None


class _Lines:
    """Progress for a log file (stderr not a terminal): a line at most every ``every`` seconds."""

    def __init__(self, desc: str, every: float = 10.0):
        self.desc = desc
        self.every = every
        self._t0 = self._last = time.monotonic()

    def __call__(self, done: int, total: int, message: str = "") -> None:
        now = time.monotonic()
        finished = total > 0 and done >= total
        if now - self._last >= self.every or (finished and now - self._t0 >= self.every):
            self._last = now
            pct = f" ({100.0 * done / total:.0f} %)" if total > 0 else ""
            logging.getLogger("photoreg.progress").info("%s: %d/%d%s%s, %.0f s", self.desc, done, total, pct,
                                                        f" {message}" if message else "", now - self._t0)
        if finished:
            self._t0 = self._last = now


class _Bar:
    def __init__(self, desc: str):
        self.desc = desc
        self._bar = None

    def __call__(self, done: int, total: int, message: str = "") -> None:
        from tqdm import tqdm

        if self._bar is None or self._bar.total != total:
            if self._bar is not None:
                self._bar.close()
            self._bar = tqdm(total=total, desc=self.desc, file=sys.stderr, leave=False, mininterval=0.5,
                             disable=None)
        self._bar.n = done
        if message:
            self._bar.set_postfix_str(message, refresh=False)
        self._bar.refresh()
        if done >= total:
            self._bar.close()
            self._bar = None


def bar(desc: str) -> ProgressFn:
    """A tqdm-backed progress callback on a terminal; when stderr is not one (a log file), a log line
    at most every 10 s."""
    try:
        tty = sys.stderr.isatty()
    except (AttributeError, ValueError):
        tty = False
    return _Bar(desc) if tty else _Lines(desc)


def track(items: Iterable, total: int | None = None, desc: str = "", progress: ProgressFn | None = None):
    """Iterate ``items`` reporting progress through ``progress`` (if given)."""
    items = list(items) if total is None else items
    n = len(items) if total is None else total
    for i, it in enumerate(items):
        yield it
        if progress is not None:
            progress(i + 1, n, desc)
