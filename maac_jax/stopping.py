"""Stopping on signals: Ctrl-C and SIGTERM only *request* a stop.

The handler sets a flag and returns, so no exception ever lands inside XLA,
orbax or its threads; the host loop (:mod:`maac_jax.runner`) reads the flag
between chunks and after each save.
"""
from __future__ import annotations

import contextlib
import os
import signal
import threading


class RunInterrupted(KeyboardInterrupt):
    """Training stopped on request (a signal), after checkpointing the last completed chunk."""


class _StopFlag:
    requested = False
    depth = 0  # nesting of stop_on_signals


_STOP = _StopFlag()


def stop_requested() -> bool:
    """True once Ctrl-C or SIGTERM arrived inside :func:`stop_on_signals`."""
    return _STOP.requested


def request_stop(signum=None, frame=None) -> None:
    """The signal handler: records the request and returns (never raises)."""
    del frame
    if not _STOP.requested:
        _STOP.requested = True
        name = signal.Signals(signum).name if signum else "stop"
        # os.write, not sys.stderr: the handler may run in the middle of a
        # buffered write to stderr (the progress line), which must not re-enter.
        os.write(2, f"\n{name} received: stopping after the current chunk (and any save in "
                    "progress), then saving a checkpoint\n".encode())


@contextlib.contextmanager
def stop_on_signals(signals=(signal.SIGINT, signal.SIGTERM)):
    """Within this block Ctrl-C / SIGTERM set the stop flag instead of raising.

    The outermost block clears the flag on entry; if a stop was requested and
    nothing inside raised (the signal came after the last check), it raises
    :class:`RunInterrupted` on exit.  Outside the main thread it does nothing.
    Previous handlers are restored on exit.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    if _STOP.depth == 0:
        _STOP.requested = False
    # A signal the process was started to ignore (``nohup``, ``&`` in scripts) stays ignored.
    previous = {s: signal.signal(s, request_stop) for s in signals if signal.getsignal(s) is not signal.SIG_IGN}
    _STOP.depth += 1
    ok = False
    try:
        yield
        ok = True
    finally:
        _STOP.depth -= 1
        for s, h in previous.items():
            signal.signal(s, h)
    if ok and _STOP.depth == 0 and _STOP.requested:
        raise RunInterrupted("stopped on a signal")
