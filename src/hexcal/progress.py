"""Progress of long steps: a bar on a terminal (with tqdm), else a line now and then on the log.

Long steps (reading a big data file, forward kinematics of many poses, calibration iterations, a
study's calibrations) report through a :class:`Progress`. Nothing shows for a step that ends within
:data:`DELAY` seconds, so short runs stay quiet. A longer one shows

* a tqdm bar on stderr when stderr is a terminal and tqdm (the ``plot`` extra) is installed;
* otherwise (piped or logged output, or no tqdm) a line on the ``hexcal.progress`` logger at INFO level
  every :data:`INTERVAL` seconds and one when it ends: ``reading data.csv: 41000 of 100000 rows (2.0 s)``.

The library only logs; the command line shows the ``hexcal.progress`` lines on stderr (not with
``--quiet``), and a Python user sees them with ``logging.basicConfig(level=logging.INFO)``. Bars are
only drawn when that logger is enabled for INFO, so a library user who did not ask sees nothing.
"""

from __future__ import annotations

import logging
import sys
import time

__all__ = ["DELAY", "INTERVAL", "Progress", "logger", "stage"]

logger = logging.getLogger("hexcal.progress")

#: Seconds a step may take before its progress shows.
DELAY = 1.0
#: Seconds between two progress lines of one step (when no bar is drawn).
INTERVAL = 5.0


def _bar(total: int | None, description: str, unit: str):
    """A tqdm bar on a terminal that appears after :data:`DELAY` seconds; None without a terminal or tqdm."""
    if not sys.stderr.isatty():
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, desc=description, unit=unit, leave=False, file=sys.stderr, delay=DELAY)


class Progress:
    """Progress of one step: ``done`` out of ``total`` units.

    Parameters
    ----------
    description : str
        What the step does, e.g. ``"reading data.csv"``.
    total : int, optional
        Units of work; None when unknown (iterations up to a limit).
    unit : str
        What is counted (``"rows"``, ``"poses"``, ``"iterations"``).
    note : callable, optional
        ``note()`` gives a short text added to each line, e.g. the current cost.

    Examples
    --------
    >>> with Progress("solving", 3, "poses") as progress:
    ...     progress.update(3)
    >>> progress.done
    3
    """

    def __init__(self, description: str, total: int | None = None, unit: str = "", note=None):
        self.description, self.total, self.unit, self.note = description, total, unit, note
        self.done = 0
        self._began = self._last = time.monotonic()
        self._shown = False
        self._bar = _bar(total, description, unit) if logger.isEnabledFor(logging.INFO) else None

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *_) -> None:
        self.close()

    def _line(self, now: float, final: bool = False) -> str:
        if final:
            count = f"{self.done} {self.unit} in {now - self._began:.1f} s"
        else:
            total = f" of {self.total}" if self.total is not None else ""
            count = f"{self.done}{total} {self.unit} ({now - self._began:.1f} s)"
        note = f", {self.note()}" if self.note is not None else ""
        return f"{self.description}: {count}{note}"

    def update(self, count: int = 1) -> None:
        """Count ``count`` more units done."""
        self.done += count
        if self._bar is not None:
            self._bar.update(count)
            return
        now = time.monotonic()
        if now - self._began >= DELAY and (not self._shown or now - self._last >= INTERVAL):
            logger.info(self._line(now))
            self._shown, self._last = True, now

    def set(self, done: int) -> None:
        """Set the units done (for a step that knows its count rather than its increments)."""
        self.update(done - self.done)

    def close(self, completed: bool = True) -> None:
        """End the step: the bar goes; a completed step that showed lines gets a last one."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        elif self._shown and completed:
            logger.info(self._line(time.monotonic(), final=True))
            self._shown = False


def stage(message: str) -> None:
    """Say that a stage of a long job begins (one line on the progress log, shown at once)."""
    logger.info(message)
