"""Stopping a run on SIGINT or SIGTERM at the next safe point, and running long calls so that the signal is seen.

Python runs a signal handler only in the main thread and only between bytecodes: while the main thread sits in
one long call into native code (a cvxpy solver, a large kernel) the handler waits until the call returns, which
can be minutes. Two tools make a run stop within seconds:

* :class:`SignalScope` (``with SignalScope():``) replaces the SIGINT and SIGTERM handlers by one that records the
  request. The runners look at it between chunks and steps (:func:`check`) and raise :class:`Interrupted` there,
  where their state is consistent and may be checkpointed. A second signal exits at once (status 128 + the
  signal number); so does a watchdog when the run has not stopped ``grace_s`` seconds after the first signal.
* :func:`call` runs a function in a worker thread while the main thread waits on it in short slices, so that the
  handler runs and :class:`Interrupted` is raised within ``poll_s`` even while the worker is in native code. A
  thread cannot be killed: the worker is a daemon thread, abandoned (told to stop at its next
  :func:`stop_if_cancelled`) and gone with the process.

Outside a scope, or outside the main thread (where no handler can be installed), :func:`call` simply calls the
function and :func:`check` never raises.
"""

from __future__ import annotations

import logging
import os
import signal
import threading
from collections.abc import Callable, Sequence
from types import FrameType, TracebackType
from typing import Any, TypeVar

import torch

from ._validation import check_positive

__all__ = ["Interrupted", "SignalScope", "requested", "check", "call", "stop_if_cancelled"]

logger = logging.getLogger(__name__)
T = TypeVar("T")


class Interrupted(BaseException):
    """A run stopped on a signal.

    A ``BaseException`` like ``KeyboardInterrupt``, so that ``except Exception`` clauses on the way up do not
    swallow the stop request; not a ``KeyboardInterrupt``, because Lightning's ``Trainer.fit`` turns that one
    into ``sys.exit(1)`` after its own clean-up and the caller would never learn where the run stopped.

    Attributes:
        signum: the signal (``signal.SIGINT``, ``signal.SIGTERM``).
        safe: raised between work items (chunks, steps), where the stage's state is consistent and may be
            checkpointed; False when raised while a worker was still computing (:func:`call`).
        stage: the stage that was running (set by the runner; None between stages).
        resume: how to resume, in words (set by the runner).
        resumable: whether the runner kept checkpoints to resume from (set by the runner).
    """

    def __init__(self, signum: int, *, safe: bool = True, stage: str | None = None,
                 resume: str | None = None, resumable: bool = False) -> None:
        super().__init__(signum)
        self.signum = int(signum)
        self.safe = bool(safe)
        self.stage = stage
        self.resume = resume
        self.resumable = bool(resumable)

    @property
    def signal_name(self) -> str:
        try:
            return signal.Signals(self.signum).name
        except ValueError:
            return f"signal {self.signum}"

    @property
    def exit_code(self) -> int:
        """The shell's convention for a process ended by a signal: 128 + its number."""
        return 128 + self.signum

    def __str__(self) -> str:
        where = f" in stage {self.stage!r}" if self.stage else ""
        return f"interrupted by {self.signal_name}{where}" + (f"; {self.resume}" if self.resume else "")


# ------------------------------------------------------------------------------------------ the signal handler
class _State:
    def __init__(self) -> None:
        self.depth = 0
        self.signum: int | None = None
        self.grace_s = 20.0
        self.watchdog: threading.Timer | None = None
        self.previous: dict[int, Any] = {}


_STATE = _State()


def _signal_name(signum: int) -> str:
    return Interrupted(signum).signal_name


def _exit_now(signum: int, why: str) -> None:
    logger.error("%s: exiting now (status %d) without clean-up", why, 128 + signum)
    for handler in logging.getLogger().handlers + logging.getLogger("sdeoc_torch").handlers:
        try:
            handler.flush()
        except Exception:  # noqa: BLE001 -- exiting anyway; a broken handler must not stop the exit
            pass
    os._exit(128 + signum)


def _handle(signum: int, frame: FrameType | None) -> None:
    if _STATE.signum is not None:
        _exit_now(signum, f"second signal ({_signal_name(signum)})")
    _STATE.signum = signum
    logger.warning("received %s: stopping at the next safe point (within seconds; send it again to stop at once)",
                   _signal_name(signum))
    watchdog = threading.Timer(_STATE.grace_s, _exit_now,
                               (signum, f"still running {_STATE.grace_s:g} s after {_signal_name(signum)}"))
    watchdog.daemon = True
    _STATE.watchdog = watchdog
    watchdog.start()


class SignalScope:
    """Within the scope, SIGINT and SIGTERM request a stop instead of ending (or being ignored by) the process.

    Scopes nest (only the outermost installs and restores the handlers). In a thread other than the main one
    the scope does nothing: Python allows signal handlers in the main thread only.

    Args:
        signals: the signals handled.
        grace_s: seconds after the first signal before the watchdog exits the process (status 128 + signal).
    """

    def __init__(self, signals: Sequence[int] = (signal.SIGINT, signal.SIGTERM), grace_s: float = 20.0) -> None:
        self.signals = tuple(int(s) for s in signals)
        self.grace_s = check_positive(grace_s, "grace_s")
        self.installed = False

    def __enter__(self) -> SignalScope:
        if threading.current_thread() is not threading.main_thread():
            return self
        _STATE.depth += 1
        if _STATE.depth == 1:
            _STATE.signum = None
            _STATE.grace_s = self.grace_s
            _STATE.previous = {s: signal.signal(s, _handle) for s in self.signals}
            self.installed = True
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        _STATE.depth -= 1
        if _STATE.depth == 0 and self.installed:
            for s, previous in _STATE.previous.items():
                signal.signal(s, previous)
            if _STATE.watchdog is not None:
                _STATE.watchdog.cancel()
                _STATE.watchdog = None
            _STATE.signum = None
            self.installed = False


def active() -> bool:
    """Whether a :class:`SignalScope` is open (in the main thread)."""
    return _STATE.depth > 0


def requested() -> int | None:
    """The signal received in the open scope, or None."""
    return _STATE.signum


def check() -> None:
    """Raise :class:`Interrupted` (``safe=True``) when a stop was requested; call it between work items."""
    signum = _STATE.signum
    if signum is not None:
        raise Interrupted(signum, safe=True)


# ------------------------------------------------------------------------------------------------ the worker
_LOCAL = threading.local()


def stop_if_cancelled() -> None:
    """In a worker of :func:`call` whose caller has been interrupted: raise :class:`Interrupted`, so that an
    abandoned computation stops at its next report instead of running on. Elsewhere: nothing."""
    cancelled: threading.Event | None = getattr(_LOCAL, "cancelled", None)
    if cancelled is not None and cancelled.is_set():
        raise Interrupted(_STATE.signum or signal.SIGINT, safe=False)


def call(fn: Callable[..., T], *args: Any, poll_s: float = 0.1, **kwargs: Any) -> T:
    """``fn(*args, **kwargs)``, in a worker thread while a :class:`SignalScope` is open in the main thread.

    Returns what ``fn`` returns and raises what it raises (the same exception object). When a stop is requested
    meanwhile, raises :class:`Interrupted` (``safe=False``) within ``poll_s`` seconds, leaving the worker behind.
    The worker runs with the caller's autograd mode (thread-local in torch); torch's default dtype and thread
    count are process-wide already. Outside a scope or off the main thread: a plain call.
    """
    if not active() or threading.current_thread() is not threading.main_thread():
        return fn(*args, **kwargs)
    check()
    box: dict[str, Any] = {}
    cancelled = threading.Event()
    grad = torch.is_grad_enabled()

    def work() -> None:
        _LOCAL.cancelled = cancelled
        try:
            with torch.set_grad_enabled(grad):
                box["result"] = fn(*args, **kwargs)
        except BaseException as e:  # noqa: BLE001 -- handed to the caller, who re-raises it
            box["error"] = e

    worker = threading.Thread(target=work, name=f"sdeoc-{getattr(fn, '__name__', 'call')}", daemon=True)
    worker.start()
    while True:
        worker.join(poll_s)
        if not worker.is_alive():
            break
        signum = _STATE.signum
        if signum is not None:
            cancelled.set()
            raise Interrupted(signum, safe=False)
    if "error" in box:
        raise box["error"]
    return box["result"]
