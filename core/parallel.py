"""Threads for the independent pieces of one computation (one evaluation of J and dJ/dθ).

The expensive part of a long-term prediction is many independent numpy operations on arrays
of a few hundred rows: the kernel expectations of each output pair (a, b) of the GP
(:func:`core.kernels.se_moments`). (The chain rule to the policy's parameters is one
reverse-mode sweep, :mod:`core.propagate`, too cheap to share out.) numpy releases the GIL
inside its matrix products and element-wise loops, so threads run them on several cores at
once -- but only where each task is large enough: the Python between those operations holds
the GIL, and on a quiet 2-core machine two threads took 1.1 times as long as one for
J + dJ/dθ at the cart-pole size (n = 250) and 0.77 times as long at the
cart-double-pendulum size (sparse, M = 400, E = 6; README, "Speed of J and dJ/dθ: threads"),
which is why ``pilco optimize`` uses one thread for small models unless told otherwise.

:class:`Workers` is the one object that owns such threads. It is created by whoever runs the
computation (a CLI stage, a benchmark, a notebook), passed down explicitly to the functions
that can use it, and closed at the end (it is a context manager); nothing in :mod:`core`
creates one behind the caller's back. ``None`` or ``Workers(1)`` runs every task in order in
the calling thread.

Results do not depend on the number of threads: a computation is always cut into the same
tasks (by output pair, never by the number of threads), each task is computed by the same
code whichever thread runs it, and every task writes its own part of the result. With one
BLAS thread (pilco's default, ``OPENBLAS_NUM_THREADS=1``, set by :mod:`pilco_cli` and the
tests) the results are bit-identical for any number of threads (tested in
tests/core/test_parallel.py). A multi-threaded BLAS inside the worker threads would
oversubscribe the cores: keep it at one thread when using more than one worker.

Memory: at most ``threads`` tasks run at once, and each allocates only its own temporaries
(one n x n matrix per output pair), so the peak grows by that much per extra thread.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

__all__ = ["Workers", "default_threads", "run_tasks"]

T = TypeVar("T")
R = TypeVar("R")


def default_threads() -> int:
    """The cores this process may run on (its CPU affinity; ``os.cpu_count()`` otherwise)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


class Workers:
    """A pool of ``threads`` threads for independent numpy tasks (module docstring).

    Parameters
    ----------
    threads : int
        Number of threads, >= 1. With 1 no thread is started and tasks run in the caller.

    Raises
    ------
    ValueError
        ``threads`` is not a positive integer.

    Examples
    --------
    >>> with Workers(2) as w:
    ...     w.map(lambda k: k * k, range(4))
    [0, 1, 4, 9]
    """

    def __init__(self, threads: int = 1) -> None:
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
            raise ValueError(f"threads must be a positive integer, got {threads!r}")
        self.threads = threads
        self._pool: ThreadPoolExecutor | None = (
            ThreadPoolExecutor(threads, thread_name_prefix="pilco-worker") if threads > 1 else None
        )

    def map(self, fn: Callable[[T], R], items: Iterable[T]) -> list[R]:
        """``[fn(x) for x in items]``, the calls spread over the threads, results in order.

        An exception in a task is raised here (after the other tasks finished).
        """
        items = list(items)
        if self._pool is None or len(items) < 2:
            return [fn(x) for x in items]
        return list(self._pool.map(fn, items))

    def close(self) -> None:
        """Stop the threads (idempotent); the object then runs tasks in the caller.

        Tasks not yet started are dropped (after Ctrl-C or an error in the caller), the
        running ones finish first.
        """
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def __enter__(self) -> Workers:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Workers({self.threads})"


def run_tasks(workers: Workers | None, fn: Callable[[T], R], items: Iterable[T]) -> list[R]:
    """:meth:`Workers.map`, or a plain loop in order when ``workers`` is None."""
    if workers is None:
        return [fn(x) for x in items]
    return workers.map(fn, items)
