"""Studies as tasks on any concurrent.futures.Executor: serial, local processes, Dask, MPI.

A study (a Monte Carlo, a sweep, an attack-aware design) is a list of :class:`Task`: a
module-level function of picklable arguments. Each task's random draws come from the
SeedSequences of testudo.agents.noise, keyed by the scenario's seed and the Monte Carlo run's
index, never from a stream shared with another task; the results are put back in task order.
So a study gives the same numbers whatever runs it: serially (``executor=None``), on a
``ProcessPoolExecutor``, on a Dask client's ``get_executor()`` or on an ``MPIPoolExecutor``,
with any number of workers finishing in any order (docs/studies.md).

The engine is the executor's: this module only submits, waits, retries a task once when its
worker failed (a killed worker, a broken pool), and on an interrupt cancels what is queued.

Every process of a study runs its BLAS (OpenBLAS: numpy's and scipy's) on one thread
(BLAS_THREADS): the serial study while it runs (:func:`study_threads`), every task on whatever
executor (:func:`one_blas_thread`), and a LocalPool worker for its whole life. The engine's
products are a few hundred rows by 2 to 4 columns: a second BLAS thread did almost none of the
work and spun waiting for it, and two workers with a spinning thread each oversubscribed two
cores (docs/performance.md).
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import dataclasses
import importlib
import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from threadpoolctl import threadpool_limits

from testudo.model.errors import ArgumentError, StudyError, TestudoError

RETRIES = 1  # a task whose worker failed is submitted once more
DASK_TIMEOUT_S = 10.0  # a --dask scheduler that does not answer within this is refused
DASK_EXTRA = "pip install 'testudo[dask]'"
BLAS_THREADS = 1  # BLAS threads per process of a study, serial or a worker (module docstring)


@dataclasses.dataclass(frozen=True)
class Task:
    """One unit of a study: `fn(*args)` on a worker.

    Attributes:
        name: what the task is, for a failure's message ("runs 0..49", "cell alpha=0.3").
        fn: a module-level function (picklable by reference).
        args: its picklable arguments.
    """

    name: str
    fn: Callable[..., Any]
    args: tuple


def check_executor(executor: object) -> None:
    """An ArgumentError unless `executor` is None or a concurrent.futures.Executor."""
    if executor is not None and not isinstance(executor, cf.Executor):
        raise ArgumentError(
            f"executor: must be a concurrent.futures.Executor (or None: serial), got "
            f"{type(executor).__name__}"
        )


def run_tasks(
    tasks: Sequence[Task],
    executor: cf.Executor | None,
    *,
    on_done: Callable[[int], None] | None = None,
    what: str = "study",
) -> list[Any]:
    """Every task's result, in task order.

    Args:
        tasks: the study's tasks.
        executor: None (one after the other, here) or any concurrent.futures.Executor.
        on_done: called with a task's index as it finishes (progress counts finished tasks).
        what: the study's name, for the message of a task that failed twice.

    A task that raises a testudo error or a ValueError (the same on every worker) stops the
    study with that error; any other failure (its worker died, the pool broke) is retried once,
    then a StudyError names the task and the error. On an interrupt (Ctrl-C) the tasks still
    queued are cancelled and nothing is returned.
    """
    check_executor(executor)
    done = on_done or (lambda _i: None)
    if executor is None:
        out = []
        for i, t in enumerate(tasks):
            out.append(t.fn(*t.args))
            done(i)
        return out
    results: list[Any] = [None] * len(tasks)
    tries = [0] * len(tasks)
    pending: dict[cf.Future, int] = {}
    try:
        for i, t in enumerate(tasks):
            pending[_submit(executor, t)] = i
        while pending:
            finished, _ = cf.wait(list(pending), return_when=cf.FIRST_COMPLETED)
            for f in finished:
                i = pending.pop(f)
                exc = f.exception()
                if exc is None:
                    results[i] = f.result()
                    done(i)
                    continue
                if isinstance(exc, TestudoError | ValueError):
                    raise exc
                if tries[i] >= RETRIES:
                    raise StudyError(
                        f"{what}: task {tasks[i].name} failed twice: {type(exc).__name__}: "
                        f"{str(exc).splitlines()[0] if str(exc) else 'no message'}"
                    ) from None
                tries[i] += 1
                pending[_submit(executor, tasks[i])] = i
    finally:
        for f in pending:  # an interrupt or a failure: what is still queued never runs
            f.cancel()
    return results


def task_mapper(
    executor: cf.Executor, what: str, on_done: Callable[[int], None] | None = None
) -> Callable[[Callable, list[tuple[str, tuple]]], list]:
    """The `mapper` the agents layer takes (agents/sweep.py, agents/robust_design.py):
    mapper(fn, [(name, args), ...]) runs each as a Task on `executor`, results in order."""

    def run(fn: Callable, jobs: list[tuple[str, tuple]]) -> list:
        tasks = [Task(name, fn, args) for name, args in jobs]
        return run_tasks(tasks, executor, on_done=on_done, what=what)

    return run


def _submit(executor: cf.Executor, task: Task) -> cf.Future:
    """executor.submit, or a failed future when the executor refuses (a broken pool)."""
    try:
        return executor.submit(one_blas_thread, task.fn, *task.args)
    except (BrokenProcessPool, RuntimeError, OSError) as exc:
        f: cf.Future = cf.Future()
        f.set_exception(exc)
        return f


def study_threads() -> threadpool_limits:
    """A context manager: BLAS_THREADS BLAS threads in this process while a study runs (as
    each worker runs), the previous count restored after."""
    return threadpool_limits(limits=BLAS_THREADS, user_api="blas")


def one_blas_thread(fn: Callable[..., Any], *args: Any) -> Any:
    """fn(*args) under study_threads(): how every task runs, on any executor's worker."""
    with study_threads():
        return fn(*args)


def limit_worker_threads() -> None:
    """A LocalPool worker's initializer: BLAS_THREADS BLAS threads for the worker's life."""
    threadpool_limits(limits=BLAS_THREADS, user_api="blas")


def chunks(n: int, size: int) -> list[tuple[int, int]]:
    """[lo, hi) pieces of range(n), each `size` long but never 1 unless n is (a last piece of
    one joins the one before it: see agents/batched.py on one-run chunks)."""
    size = max(1, size)
    out = [(lo, min(n, lo + size)) for lo in range(0, n, size)]
    if len(out) > 1 and out[-1][1] - out[-1][0] == 1:
        out[-2:] = [(out[-2][0], n)]
    return out


class LocalPool(cf.Executor):
    """`workers` local processes (a ProcessPoolExecutor) that starts a new pool when a worker
    died: a broken pool refuses every task, and the retry of a task lost with it needs a live
    one. It is still the standard library's pool that schedules. Each worker runs its BLAS on
    BLAS_THREADS threads (limit_worker_threads)."""

    def __init__(self, workers: int) -> None:
        self.workers = workers
        self._pool = self._start()

    def _start(self) -> cf.ProcessPoolExecutor:
        return cf.ProcessPoolExecutor(self.workers, initializer=limit_worker_threads)

    def submit(self, fn, /, *args, **kwargs) -> cf.Future:
        """Executor.submit; a pool broken by a dead worker is started afresh for this task
        (the study's retry then runs on the new pool)."""
        try:
            return self._pool.submit(fn, *args, **kwargs)
        except BrokenProcessPool:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = self._start()
            return self._pool.submit(fn, *args, **kwargs)

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        """Executor.shutdown of the current pool."""
        self._pool.shutdown(wait=wait, cancel_futures=cancel_futures)


def local_workers(workers: int) -> int:
    """The number of processes `workers` asks for: 0 means every core; below 0 is refused."""
    if workers < 0:
        raise ArgumentError(f"workers: must be 0 (every core) or more, got {workers}")
    return workers or os.cpu_count() or 1


@contextlib.contextmanager
def open_executor(workers: int | None = None, dask: str | None = None) -> Iterator[Any]:
    """The executor of the CLI's --workers N / --dask tcp://HOST:PORT (None: serial).

    Args:
        workers: local processes (0: every core); None: not asked.
        dask: the address of a running Dask scheduler; needs the extra `testudo[dask]`.

    Yields:
        None, a :class:`LocalPool`, or the Dask client's executor; closed on leaving, and on
        an interrupt with the queued tasks cancelled.
    """
    if workers is not None and dask is not None:
        raise ArgumentError("workers: give workers or dask, not both")
    if dask is not None:
        with _dask_client(dask) as client:
            yield client.get_executor()
        return
    if workers is None:
        yield None
        return
    pool = LocalPool(local_workers(workers))
    try:
        yield pool
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown()


@contextlib.contextmanager
def _dask_client(address: str) -> Iterator[Any]:
    """A dask.distributed Client of the scheduler at `address`, or an ArgumentError."""
    try:
        distributed = importlib.import_module("distributed")
    except ModuleNotFoundError:
        raise ArgumentError(f"dask: needs Dask's distributed, an optional extra: {DASK_EXTRA}") \
            from None  # fmt: skip
    try:
        client = distributed.Client(address, timeout=DASK_TIMEOUT_S)
    except (OSError, TimeoutError, ValueError) as exc:
        raise ArgumentError(
            f"dask: no Dask scheduler answered at {address} within {DASK_TIMEOUT_S:g} s "
            f"({type(exc).__name__})"
        ) from None
    try:
        yield client
    finally:
        client.close()
