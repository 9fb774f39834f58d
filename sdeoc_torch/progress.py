"""Progress of long-running work: start and end lines, periodic counters, and the hook lower layers report to.

A runner opens one :class:`StageProgress` per stage (``with StageProgress("data", total=120, unit="chunks")``).
While it is open:

* its start and its end (with the elapsed time) are logged on the ``sdeoc_torch.progress`` logger (INFO);
* a background thread shows the current counter every :attr:`ProgressOptions.every_s` seconds: a log line, or a
  bar redrawn in place when the output stream is a terminal; each period the counter is also handed to
  ``on_tick`` (the runners write it to TensorBoard through their Reporter);
* code anywhere below the runner calls :func:`note` (``note(solver="CLARABEL")``) or :func:`advance`; the values
  appear in the next counter. With no stage open both do nothing, so library code may call them unconditionally.

Only the standard library is imported, so that every layer of the package may report here.
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType
from typing import Any, TextIO

from ._validation import check_positive

__all__ = ["ProgressOptions", "StageProgress", "current", "note", "advance", "LOGGER_NAME"]

#: the logger every progress line goes to
LOGGER_NAME = "sdeoc_torch.progress"
logger = logging.getLogger(LOGGER_NAME)

#: scalars shown in a counter line (those of the latest step, most recent last)
_MAX_SCALARS = 6


@dataclass(frozen=True)
class ProgressOptions:
    """How the progress of a run is shown.

    Attributes:
        every_s: period of the counter (a log line, and ``on_tick``), in seconds.
        bar: draw a bar redrawn in place on ``stream`` instead of counter log lines: True, False, or None (a bar
            when ``stream`` is a terminal).
        bar_every_s: redraw period of the bar, in seconds.
        stream: where the bar goes (None: ``sys.stderr`` as it is when the stage opens).
        enabled: False shows nothing at all (e.g. the non-zero ranks of a multi-process run).
    """

    every_s: float = 10.0
    bar: bool | None = None
    bar_every_s: float = 0.5
    stream: TextIO | None = None
    enabled: bool = True

    def __post_init__(self) -> None:
        check_positive(self.every_s, "progress.every_s")
        check_positive(self.bar_every_s, "progress.bar_every_s")


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def _duration(seconds: float) -> str:
    if seconds < 60:
        return f"{seconds:.1f} s"
    minutes, s = divmod(round(seconds), 60)
    return f"{minutes} min {s:02d} s" if minutes < 60 else f"{minutes // 60} h {minutes % 60:02d} min"


class StageProgress:
    """The progress of one stage (a context manager); thread-safe, so worker threads may report to it.

    Args:
        name: the stage (every line starts with it).
        total: work items of the stage (chunks, steps), if known; :meth:`update` may set it later.
        unit: what the items are ("chunks", "steps", ...).
        options: how it is shown (default :class:`ProgressOptions`).
        on_tick: called with this object once per counter period (from the background thread) and once when
            the stage ends.
        clock: seconds of a monotonic clock (replaceable in tests).
    """

    def __init__(self, name: str, total: int | None = None, unit: str = "steps",
                 options: ProgressOptions | None = None,
                 on_tick: Callable[[StageProgress], None] | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.name = str(name)
        self.unit = str(unit)
        self.options = options if options is not None else ProgressOptions()
        self.on_tick = on_tick
        self.clock = clock
        self.total: int | None = None if total is None else int(total)
        self.done = 0
        #: explicit notes (``note(solver=...)``), in the order first given
        self.fields: dict[str, Any] = {}
        #: latest ``(step, value)`` per reported scalar tag, least recent first
        self.scalars: dict[str, tuple[int, float]] = {}
        #: counter periods emitted so far
        self.ticks = 0
        self.status = "running"
        self._lock = threading.RLock()
        self._t0: float | None = None
        self._t1: float | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._stream: TextIO | None = None
        self._bar = False
        self._bar_drawn = False

    # -- reporting (any thread)
    def advance(self, n: int = 1) -> None:
        """``n`` more items done."""
        with self._lock:
            self.done += int(n)

    def update(self, done: int | None = None, total: int | None = None, unit: str | None = None) -> None:
        """Set the items done, the total and/or what the items are."""
        with self._lock:
            if done is not None:
                self.done = int(done)
            if total is not None:
                self.total = int(total)
            if unit is not None:
                self.unit = str(unit)

    def note(self, **fields: Any) -> None:
        """Values shown in the counter until replaced (``solver="CLARABEL"``, ``iteration=3``)."""
        with self._lock:
            self.fields.update(fields)

    def scalar(self, tag: str, value: float, step: int = 0) -> None:
        """A reported scalar: the latest step's scalars are shown in the counter."""
        with self._lock:
            self.scalars.pop(tag, None)
            self.scalars[tag] = (int(step), float(value))

    # -- reading
    def elapsed(self) -> float:
        """Seconds since the stage opened (until it closed, once closed)."""
        if self._t0 is None:
            return 0.0
        return (self._t1 if self._t1 is not None else self.clock()) - self._t0

    def fraction(self) -> float | None:
        """Share of the items done, when the total is known."""
        with self._lock:
            return None if not self.total else min(1.0, self.done / self.total)

    def describe(self, scalars: bool = True) -> str:
        """The counter: ``"data: 40/120 chunks (33%), 12.1 s, about 24.2 s left; solver=CLARABEL"``, then (with
        ``scalars``) the scalars reported at the latest step."""
        with self._lock:
            elapsed = self.elapsed()
            parts = [f"{self.name}:"]
            if self.total:
                frac = min(1.0, self.done / self.total)
                parts.append(f"{min(self.done, self.total)}/{self.total} {self.unit} ({100 * frac:.0f}%),")
            elif self.done:
                parts.append(f"{self.done} {self.unit},")
            parts.append(_duration(elapsed))
            text = " ".join(parts)
            if self.total and 0 < self.done < self.total:
                text += f", about {_duration(elapsed * (self.total - self.done) / self.done)} left"
            extra = [f"{k}={_fmt(v)}" for k, v in self.fields.items()]
            if scalars and self.scalars:
                last = next(reversed(self.scalars.values()))[0]
                latest = [f"{k}={_fmt(v)}" for k, (s, v) in self.scalars.items() if s == last][-_MAX_SCALARS:]
                extra.append(f"step {last}: " + " ".join(latest) if last else " ".join(latest))
            return text + ("; " + "; ".join(extra) if extra else "")

    # -- life cycle
    def __enter__(self) -> StageProgress:
        self.start()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if exc is None:
            self.close("done")
        elif isinstance(exc, Exception):
            self.close("failed")
        else:  # KeyboardInterrupt, an interruption request, SystemExit
            self.close("stopped")

    def start(self) -> None:
        """Log the start and start the background counter."""
        self._t0 = self.clock()
        _push(self)
        if not self.options.enabled:
            return
        self._stream = self.options.stream if self.options.stream is not None else sys.stderr
        bar = self.options.bar
        self._bar = bool(_isatty(self._stream) if bar is None else bar)
        total = f" ({self.total} {self.unit})" if self.total else ""
        logger.info("stage %r started%s", self.name, total)
        self._thread = threading.Thread(target=self._beat, name=f"progress-{self.name}", daemon=True)
        self._thread.start()

    def close(self, status: str = "done") -> None:
        """Stop the counter and log the end: ``status`` ("done", "failed", "stopped") and the elapsed time."""
        if self._t1 is not None:
            return
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
        self._t1 = self.clock()
        self.status = status
        _pop(self)
        if not self.options.enabled:
            return
        self._clear_bar()
        if self.on_tick is not None:
            self.on_tick(self)
        counter = self.describe(scalars=False).split(":", 1)[1].strip()
        if status == "done":
            logger.info("stage %r done in %s (%s)", self.name, _duration(self.elapsed()), counter)
        else:
            logger.warning("stage %r %s after %s (%s)", self.name, status, _duration(self.elapsed()), counter)

    def tick(self) -> None:
        """Emit the counter now: a log line (or a bar redraw) and ``on_tick``."""
        with self._lock:
            self.ticks += 1
        if self._bar:
            self._draw_bar()
        else:
            logger.info("%s", self.describe())
        if self.on_tick is not None:
            self.on_tick(self)

    def _beat(self) -> None:
        """The background counter: ``tick`` every ``every_s``; with a bar, a redraw every ``bar_every_s``."""
        every = self.options.every_s
        period = self.options.bar_every_s if self._bar else every
        next_tick = time.monotonic() + every
        while not self._stop.wait(min(period, every)):
            # a failing counter (a closed stream, a logger that raises) must never stop the work it reports on
            try:
                if time.monotonic() >= next_tick:
                    next_tick += every
                    self.tick()
                elif self._bar:
                    self._draw_bar()
            except Exception:  # see above: logged once, then the counter goes quiet
                logger.exception("progress counter of stage %r failed; it stops", self.name)
                return

    def _draw_bar(self) -> None:
        stream = self._stream
        if stream is None:
            return
        frac = self.fraction()
        width = 24
        filled = "" if frac is None else "#" * round(width * frac)
        bar = f"[{filled:<{width}}] " if frac is not None else ""
        with self._lock:
            stream.write("\r\x1b[K" + bar + self.describe()[:160])
            stream.flush()
            self._bar_drawn = True

    def _clear_bar(self) -> None:
        if self._bar_drawn and self._stream is not None:
            with self._lock:
                self._stream.write("\r\x1b[K")
                self._stream.flush()
                self._bar_drawn = False


def _isatty(stream: Any) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False


# ---------------------------------------------------------------------------------------------- the open stages
_LOCK = threading.Lock()
_OPEN: list[StageProgress] = []


def _push(stage: StageProgress) -> None:
    with _LOCK:
        _OPEN.append(stage)


def _pop(stage: StageProgress) -> None:
    with _LOCK:
        if stage in _OPEN:
            _OPEN.remove(stage)


def current() -> StageProgress | None:
    """The innermost open stage (of any thread), or None."""
    with _LOCK:
        return _OPEN[-1] if _OPEN else None


def note(**fields: Any) -> None:
    """Show ``fields`` in the current stage's counter (nothing happens when no stage is open)."""
    stage = current()
    if stage is not None:
        stage.note(**fields)


def advance(n: int = 1, total: int | None = None) -> None:
    """Count ``n`` more items done in the current stage (and set its total, if given)."""
    stage = current()
    if stage is not None:
        if total is not None:
            stage.update(total=total)
        stage.advance(n)
