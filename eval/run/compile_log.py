"""When this process compiled an XLA program (or loaded one from the compilation cache).

``start()`` registers a listener for JAX's backend-compile events (``jax.monitoring``); ``times()``
gives the Unix times at which they ended. A run's summary keeps those of its own span, so a
benchmark can line the steps in a run's memory up with its compilations (``eval.bench.scale``).
"""
from __future__ import annotations

import threading

import jax.monitoring

__all__ = ["start", "times"]

_EVENT = "/jax/core/compile/backend_compile_duration"  # jax._src.dispatch.BACKEND_COMPILE_EVENT
_times: list[float] = []
_lock = threading.Lock()
_started = False


def _listener(event: str, start: float, end: float, **kwargs) -> None:
    if event == _EVENT:
        with _lock:
            _times.append(end)


def start() -> None:
    """Listen from now on (once per process: later calls do nothing)."""
    global _started
    with _lock:
        if not _started:
            jax.monitoring.register_event_time_span_listener(_listener)
            _started = True


def times(since: float = 0.0) -> list[float]:
    """The end times (Unix seconds) of the compilations since ``start()`` and ``since``."""
    with _lock:
        return [t for t in _times if t >= since]
