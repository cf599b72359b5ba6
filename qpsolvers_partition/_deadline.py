"""The ``time_limit`` setting: a deadline that every iteration of the solver checks.

A solve nests several iterations (the dual iteration inside proximal
subproblems, the augmented Lagrangian and its last-resort fallbacks, the
crossover, the box QPs of a dense P). A deadline that each loop checks and
that unwinds all of them at once, instead of a status each loop would have
to pass up through every fallback, keeps the limit a limit: without it the
fallbacks would each start again after the first one ran out of time.

The deadline lives in a context variable, so it needs no argument in every
signature and concurrent solves (threads) keep their own.
"""

from __future__ import annotations

import contextlib
import contextvars
import math
import time

_DEADLINE: contextvars.ContextVar[float] = contextvars.ContextVar("deadline", default=math.inf)


class OutOfTime(Exception):
    """Raised by :func:`check` once the solve's deadline has passed."""


@contextlib.contextmanager
def deadline(start: float, time_limit: float):
    """Within this block :func:`check` raises once ``time_limit`` seconds from ``start`` pass."""
    token = _DEADLINE.set(start + time_limit)
    try:
        yield
    finally:
        _DEADLINE.reset(token)


def current() -> float:
    """The deadline in force (a ``time.perf_counter`` value), infinite without one."""
    return _DEADLINE.get()


def passed() -> bool:
    """Whether the deadline in force has passed."""
    limit = _DEADLINE.get()
    return limit < math.inf and time.perf_counter() > limit


def check() -> None:
    """Raise :class:`OutOfTime` when the deadline has passed (a no-op without one)."""
    if passed():
        raise OutOfTime
