"""Threads for the independent pieces of one computation (one evaluation of J and dJ/dθ).

The expensive part of a long-term prediction is many independent numpy operations on arrays
of a few hundred rows: the kernel expectations of each output pair (a, b) of the GP
(:func:`core.kernels.se_moments`). (The chain rule to the policy's parameters is one
reverse-mode sweep, :mod:`core.propagate`, too cheap to share out.) numpy releases the GIL
inside its matrix products and element-wise loops, so threads run them on several cores at
once -- but only where the work between two Python statements is large enough: the Python
between those operations holds the GIL. So :func:`core.kernels.se_moments` does everything of
size n x D for all pairs at once in the calling thread and leaves only each pair's n x n
products and exponential to the tasks, and :meth:`Workers.map` hands each thread one group of
tasks per call rather than one task at a time (handing over 10 pairs one by one cost as much as
the second core gave at n = 250). Measured on a quiet 2-core machine (README, "Speed of J and
dJ/dθ: threads"): two threads take 0.83 times the time of one for J + dJ/dθ at the cart-pole
size (n = 250) and 0.68 times at the cart-double-pendulum size (sparse, M = 400, E = 6); the
rest of an evaluation (the policy, cost, trigonometric and squashing blocks, the chain rule) is
many small operations that stay on one core.

:class:`Workers` is the one object that owns such threads. It is created by whoever runs the
computation (a CLI stage, a benchmark, a notebook), passed down explicitly to the functions
that can use it, and closed at the end (it is a context manager); nothing in :mod:`core`
creates one behind the caller's back. ``None`` or ``Workers(1)`` runs every task in order in
the calling thread.

Results do not depend on the number of threads: a computation is always cut into the same
tasks (by output pair, never by the number of threads; only how the tasks are grouped onto
threads depends on it), each task is computed by the same code whichever thread runs it, and
every task writes its own part of the result. With one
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
from concurrent.futures import ThreadPoolExecutor, wait
from typing import TypeVar

__all__ = ["Workers", "default_threads", "run_tasks", "run_tasks_alongside"]

T = TypeVar("T")
R = TypeVar("R")
S = TypeVar("S")


def default_threads() -> int:
    """The cores this process may run on (its CPU affinity; ``os.cpu_count()`` otherwise)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


class Workers:
    """``threads`` threads for independent numpy tasks (module docstring).

    The calling thread is one of them: the pool holds ``threads - 1`` more.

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
            ThreadPoolExecutor(threads - 1, thread_name_prefix="pilco-worker")
            if threads > 1
            else None
        )

    def map(self, fn: Callable[[T], R], items: Iterable[T]) -> list[R]:
        """``[fn(x) for x in items]``, the calls spread over the threads, results in order.

        An exception in a task is raised here (after the other tasks finished).
        """
        return self.map_alongside(fn, items, None)[0]

    def map_alongside(
        self, fn: Callable[[T], R], items: Iterable[T], other: Callable[[], S] | None
    ) -> tuple[list[R], S | None]:
        """:meth:`map`, and ``other()`` in the calling thread while the pool works.

        Steps: 1) deal the items round-robin into ``k = min(threads, len(items))`` groups
        (item ``i`` to group ``i mod k``); 2) the pool's threads run groups 0 to k - 2, one
        group each, while the caller runs ``other()`` (when given) and then group k - 1, the
        smallest; 3) the results in the items' order. One hand-over per thread and call, not
        one per item: the items are small (an output pair of a few hundred rows), and handing
        each one to a thread cost more than it saved.

        Returns
        -------
        results : list
            ``[fn(x) for x in items]``.
        other_result
            ``other()``, or None when ``other`` is None.

        An exception in a task or in ``other`` is raised here (after the other groups
        finished).
        """
        # 1) groups
        items = list(items)
        k = min(self.threads, len(items))
        if self._pool is None or k < 2:
            extra = other() if other is not None else None
            return [fn(x) for x in items], extra
        groups = [items[g::k] for g in range(k)]
        # 2) groups 0..k-2 on the pool, other() and group k-1 here
        futures = [self._pool.submit(_run_group, fn, grp) for grp in groups[:-1]]
        try:
            extra = other() if other is not None else None
            last = _run_group(fn, groups[-1])
        finally:
            wait(futures)
        done = [f.result() for f in futures] + [last]
        # 3) results in order
        out: list = [None] * len(items)
        for g in range(k):
            out[g::k] = done[g]
        return out, extra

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


def _run_group(fn: Callable[[T], R], group: list[T]) -> list[R]:
    """``[fn(x) for x in group]`` (one thread's share of :meth:`Workers.map`)."""
    return [fn(x) for x in group]


def run_tasks(workers: Workers | None, fn: Callable[[T], R], items: Iterable[T]) -> list[R]:
    """:meth:`Workers.map`, or a plain loop in order when ``workers`` is None."""
    return run_tasks_alongside(workers, fn, items, None)[0]


def run_tasks_alongside(
    workers: Workers | None,
    fn: Callable[[T], R],
    items: Iterable[T],
    other: Callable[[], S] | None,
) -> tuple[list[R], S | None]:
    """:meth:`Workers.map_alongside`, or ``other()`` and a plain loop when ``workers`` is None."""
    if workers is None:
        extra = other() if other is not None else None
        return [fn(x) for x in items], extra
    return workers.map_alongside(fn, items, other)
