"""Where the studies run: in this process, on a local process pool, or on a Dask cluster.

Every study (:mod:`hexcal.reproduce`) is a list of independent tasks, each a pure module-level
function of one picklable argument that carries its own seed (a child of
:class:`numpy.random.SeedSequence`, see :func:`task_seeds`). So the results do not depend on which
executor runs the tasks or in which order they finish: :func:`run_tasks` returns them in task order.

:func:`make_executor` gives a :class:`concurrent.futures.Executor`:

* ``workers=1``: :class:`InlineExecutor`, every task runs in the calling process when submitted
  (no pool, easiest to debug and profile);
* otherwise a :class:`~concurrent.futures.ProcessPoolExecutor` with ``workers`` processes (default:
  every core this process may use), whose workers ignore Ctrl-C: the parent handles it, and
  :func:`run_tasks` then cancels the queue and ends the workers at once;
* ``scheduler="tcp://host:8786"``: a Dask distributed cluster, through ``Client(address).get_executor()``
  (the optional extra ``hexcal[dask]``), so that a sweep that outgrows one machine runs through the same
  code path.
"""

from __future__ import annotations

import os
import signal
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_EXCEPTION, Executor, Future, ProcessPoolExecutor, wait

import numpy as np

from .errors import UsageError
from .progress import Progress

__all__ = ["InlineExecutor", "make_executor", "run_tasks", "task_seeds"]


class InlineExecutor(Executor):
    """An executor that runs each task in the calling process as soon as it is submitted.

    Examples
    --------
    >>> with InlineExecutor() as executor:
    ...     executor.submit(pow, 2, 10).result()
    1024
    """

    def submit(self, fn, /, *args, **kwargs) -> Future:
        future: Future = Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except Exception as error:  # delivered by future.result(), as a pool would; Ctrl-C stops here
            future.set_exception(error)
        return future


def _ignore_interrupts() -> None:
    """Worker initializer: Ctrl-C at a terminal reaches every process; the parent alone handles it."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


class _ProcessPool(ProcessPoolExecutor):
    """A process pool whose workers leave Ctrl-C to the parent, which can stop them at once."""

    def __init__(self, max_workers: int):
        super().__init__(max_workers=max_workers, initializer=_ignore_interrupts)

    def terminate_workers(self) -> None:
        """End the worker processes now, with the tasks they run.

        The pool then finds itself broken and fails every queued task (BrokenProcessPool), closing
        its queues; cancelling those tasks first would stop it half-way there (Python 3.11 sets the
        error on the cancelled futures and raises), and its queue thread would then block the exit.
        (``ProcessPoolExecutor.terminate_workers`` from Python 3.14 on; its process table before.)
        """
        for process in list((self._processes or {}).values()):
            if process.is_alive():
                process.terminate()


class _DaskExecutor(Executor):
    """A Dask client's executor that also closes the client on shutdown."""

    def __init__(self, client):
        self._client = client
        self._executor = client.get_executor()

    def submit(self, fn, /, *args, **kwargs) -> Future:
        return self._executor.submit(fn, *args, **kwargs)

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        self._executor.shutdown(wait=wait)
        self._client.close()


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity where the platform tells it)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


#: Seconds to wait for a Dask scheduler to answer: a reachable one answers in well under a second.
CONNECT_TIMEOUT = 5.0


def _dask_executor(address: str) -> Executor:
    try:
        from distributed import Client
    except ImportError:
        raise UsageError("--scheduler needs Dask distributed: pip install 'hexcal[dask]'") from None
    try:
        client = Client(address, timeout=CONNECT_TIMEOUT)
    except (OSError, TimeoutError, ValueError) as error:
        raise UsageError(f"cannot connect to the Dask scheduler at {address} within {CONNECT_TIMEOUT:g} s: "
                         f"{error}") from None
    return _DaskExecutor(client)


def make_executor(workers: int | None = None, scheduler: str | None = None) -> Executor:
    """The executor for a study.

    Parameters
    ----------
    workers : int, optional
        Local worker processes; default every available core; 1 runs the tasks in this process.
    scheduler : str, optional
        A Dask distributed scheduler address (``tcp://host:8786``); the tasks then run on its workers,
        which need hexcal installed. Exclusive with ``workers``.

    Returns
    -------
    concurrent.futures.Executor
        Use it as a context manager (``with make_executor() as executor:``) so it is shut down.

    Raises
    ------
    UsageError
        For both arguments given, ``workers < 1``, Dask missing or the scheduler unreachable.

    Examples
    --------
    >>> with make_executor(workers=1) as executor:
    ...     type(executor).__name__
    'InlineExecutor'
    """
    if scheduler is not None:
        if workers is not None:
            raise UsageError("give either workers (a local process pool) or a Dask scheduler, not both")
        return _dask_executor(scheduler)
    if workers is not None and (isinstance(workers, bool) or int(workers) != workers or workers < 1):
        raise UsageError(f"workers: expected an integer >= 1, got {workers!r}")
    count = available_cores() if workers is None else int(workers)
    return InlineExecutor() if count == 1 else _ProcessPool(count)


def task_seeds(seed: int | np.random.SeedSequence, count: int) -> list[np.random.SeedSequence]:
    """``count`` independent seeds, one per task, the same for the same ``seed`` on every executor.

    Examples
    --------
    >>> [np.random.default_rng(s).integers(100) for s in task_seeds(7, 2)] == \\
    ...     [np.random.default_rng(s).integers(100) for s in task_seeds(7, 2)]
    True
    """
    parent = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
    # spawn() advances the parent's counter: spawn from a copy so a SeedSequence gives the same children twice
    return np.random.SeedSequence(parent.entropy, spawn_key=parent.spawn_key).spawn(count)


def _succeeded(future: Future) -> bool:
    return future.done() and not future.cancelled() and future.exception() is None


def _stop(executor: Executor, futures: list[Future]) -> None:
    """Interrupted: drop every task not started and end the running ones where the executor can."""
    terminate = getattr(executor, "terminate_workers", None)
    if terminate is not None:
        terminate()
        return
    for future in futures:
        future.cancel()
    executor.shutdown(wait=False, cancel_futures=True)


def run_tasks(function: Callable, tasks: Iterable, executor: Executor, description: str | None = None) -> list:
    """Run ``function(task)`` for every task on ``executor``; the results in task order.

    Parameters
    ----------
    function : callable
        A module-level (picklable) function of one argument.
    tasks : iterable
        Its arguments, each picklable.
    executor : concurrent.futures.Executor
    description : str, optional
        What the tasks do, for the progress (:class:`hexcal.progress.Progress`); None: no progress.

    Returns
    -------
    list
        ``[function(task) for task in tasks]``. The first task to fail raises its error; the tasks not
        started yet are cancelled. On Ctrl-C (``KeyboardInterrupt``) every task not started is
        cancelled, a local pool's workers are ended at once, and the interrupt is raised again.

    Examples
    --------
    >>> run_tasks(abs, [-1, 2, -3], InlineExecutor())
    [1, 2, 3]
    """
    tasks = list(tasks)
    progress = Progress(description, len(tasks), "tasks") if description is not None else None
    futures: list[Future] = []
    waited = False
    try:
        for task in tasks:
            future = executor.submit(function, task)
            if progress is not None:  # called at once when the future is done already (InlineExecutor)
                future.add_done_callback(lambda done: _succeeded(done) and progress.update())
            futures.append(future)
        _, pending = wait(futures, return_when=FIRST_EXCEPTION)
        waited = True
    except KeyboardInterrupt:
        _stop(executor, futures)
        raise
    finally:
        if progress is not None:
            progress.close(completed=waited and all(map(_succeeded, futures)))
    failed = [f for f in futures if f.done() and not f.cancelled() and f.exception() is not None]
    if failed:
        for future in pending:
            future.cancel()
        raise failed[0].exception()
    return [future.result() for future in futures]
