"""Raising from a signal handler without losing the signal.

A Python signal handler runs in the main thread between two bytecodes, wherever that
thread is. Inside a garbage-collection callback (JAX registers one, ``_xla_gc_callback``)
an exception raised by the handler is printed as "Exception ignored" and dropped, and the
command would go on as if no signal had come. A handler that raises first asks
``defer(signum, frame)``: inside a gc callback it sends the signal to the main thread again
a moment later, once the callback has returned, and says so; the handler then returns
without raising (or recording anything) and meets the signal again.

No JAX here: the CLI's handlers use it while the command starts.
"""

from __future__ import annotations

import gc
import signal
import threading

RETRY_SECONDS = 0.02


def in_gc_callback(frame) -> bool:
    """Whether ``frame`` (a signal handler's) is inside one of ``gc.callbacks``."""
    codes = {getattr(callback, "__code__", None) for callback in gc.callbacks}
    codes.discard(None)
    while frame is not None:
        if frame.f_code in codes:
            return True
        frame = frame.f_back
    return False


def defer(signum: int, frame) -> bool:
    """Whether the handler of ``signum`` interrupted a gc callback at ``frame``; if so the
    signal is sent to the main thread again ``RETRY_SECONDS`` later."""
    if not in_gc_callback(frame):
        return False
    timer = threading.Timer(RETRY_SECONDS, signal.pthread_kill,
                            (threading.main_thread().ident, signum))
    timer.daemon = True
    timer.start()
    return True
