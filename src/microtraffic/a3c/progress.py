"""Training progress for people: a tqdm bar on a terminal, plain periodic lines elsewhere.

A bar redraws with carriage returns, which in a log file (CI, ``nohup``, a batch job) becomes
one long unreadable line; there a line every ``interval`` seconds says the same.
"""

from __future__ import annotations

import math
import sys
import time
from typing import Protocol, TextIO

__all__ = ["ProgressDisplay", "make_progress"]


class ProgressDisplay(Protocol):
    def update(self, frames: int, *, fps: float, ret: float, bad: int) -> None: ...

    def close(self) -> None: ...


class _Silent:
    def update(self, frames: int, *, fps: float, ret: float, bad: int) -> None:
        pass

    def close(self) -> None:
        pass


def _fields(fps: float, ret: float, bad: int) -> dict[str, str]:
    out = {"fps": f"{fps:,.0f}", "ret": "-" if math.isnan(ret) else f"{ret:.3f}"}
    if bad:
        out["bad"] = str(bad)  # skipped non-finite updates
    return out


class _Bar:
    def __init__(self, total: int | None, initial: int, stream: TextIO) -> None:
        from tqdm.auto import tqdm

        self._bar = tqdm(total=total, unit="frame", dynamic_ncols=True, initial=initial,
                         file=stream)

    def update(self, frames: int, *, fps: float, ret: float, bad: int) -> None:
        self._bar.n = frames
        self._bar.set_postfix(_fields(fps, ret, bad), refresh=False)
        self._bar.refresh()

    def close(self) -> None:
        self._bar.close()


class _Lines:
    def __init__(self, total: int | None, stream: TextIO, interval: float) -> None:
        self._total, self._stream, self._interval = total, stream, interval
        self._last = time.monotonic()
        self._state: tuple[int, dict[str, str]] | None = None

    def update(self, frames: int, *, fps: float, ret: float, bad: int) -> None:
        self._state = (frames, _fields(fps, ret, bad))
        if time.monotonic() - self._last >= self._interval:
            self._write()

    def _write(self) -> None:
        if self._state is None:
            return
        frames, fields = self._state
        total = f"/{self._total:,}" if self._total else ""
        extra = "  ".join(f"{k} {v}" for k, v in fields.items())
        self._stream.write(f"frames {frames:,}{total}  {extra}\n")
        self._stream.flush()
        self._last = time.monotonic()

    def close(self) -> None:
        self._write()


def make_progress(enabled: bool, total: int | None, initial: int, *,
                  stream: TextIO | None = None, interval: float = 10.0) -> ProgressDisplay:
    """A bar if ``stream`` (default stderr) is a terminal, else a line every ``interval`` s."""
    if not enabled:
        return _Silent()
    stream = stream or sys.stderr
    if stream.isatty():
        return _Bar(total, initial, stream)
    return _Lines(total, stream, interval)
