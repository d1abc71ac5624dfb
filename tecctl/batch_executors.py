"""Where a batch's fits run: in local spawn worker processes (:func:`run_pool`) or on a Dask
distributed cluster (:func:`run_dask`). Each takes the tasks and the worker function and yields
``(task, result)`` as fits finish; a worker that dies becomes a result (``{"ok": False, "error":
DIED}``), never an exception, so one module's crash never stops the batch.

Local processes keep at most one fit per worker in flight, so when a worker process dies
(killed, out of memory, a native crash) the modules that were in flight are exactly the suspects:
a lone suspect is the one that died; several are re-run one by one in a fresh single-worker pool,
which pins the culprit and completes the innocent. Every other module goes on in a new pool. On
Dask, the scheduler retries a task whose worker died and reports it (``KilledWorker``) when that
keeps happening; other tasks carry on.

Every worker fits with one BLAS / OpenMP / torch thread, so its results equal a serial run's.
"""

from __future__ import annotations

import os
import time
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from typing import Any, Protocol, TypeVar

from tecctl.errors import ConfigError

THREAD_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")
DIED = ("worker process died while fitting this module (killed, out of memory, or a crash in "
        "native code); the other modules were not affected")


class Task(Protocol):
    def key(self) -> str: ...


T = TypeVar("T", bound=Task)
Worker = Callable[[T], dict[str, Any]]


@contextmanager
def _single_threaded_children() -> Iterator[None]:
    """Spawned workers inherit one BLAS / OpenMP thread each (set before they import numpy)."""
    saved = {k: os.environ.get(k) for k in THREAD_ENV}
    os.environ.update({k: "1" for k in THREAD_ENV})
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _init_worker() -> None:
    import torch

    torch.set_num_threads(1)


def run_pool(tasks: list[T], workers: int, fn: Worker[T]
             ) -> Iterator[tuple[T, dict[str, Any]]]:
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    pending: deque[T] = deque(tasks)
    suspects: deque[T] = deque()

    def died(t: T) -> dict[str, Any]:
        return {"ok": False, "error": DIED, "worker": "?"}

    with _single_threaded_children():
        while pending or suspects:
            if suspects:  # run each suspect alone: the one that kills its pool is the culprit
                t = suspects.popleft()
                with ProcessPoolExecutor(1, mp_context=ctx, initializer=_init_worker) as solo:
                    try:
                        yield t, solo.submit(fn, t).result()
                    except BrokenProcessPool:
                        yield t, died(t)
                continue
            pool = ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker)
            inflight: dict[Future[dict[str, Any]], T] = {}
            broken: list[T] = []
            try:
                while (pending or inflight) and not broken:
                    while pending and len(inflight) < workers:
                        t = pending.popleft()
                        try:
                            inflight[pool.submit(fn, t)] = t
                        except BrokenProcessPool:
                            pending.appendleft(t)
                            break
                    done, _ = wait(list(inflight), return_when=FIRST_COMPLETED)
                    for f in done:
                        t = inflight.pop(f)
                        try:
                            res = f.result()
                        except BrokenProcessPool:
                            broken.append(t)
                            continue
                        except Exception as exc:  # e.g. a result that cannot be pickled
                            res = {"ok": False, "error": f"worker error {type(exc).__name__}: "
                                                         f"{exc}"}
                        yield t, res
                broken.extend(inflight.values())  # in flight when the pool broke
            finally:
                pool.shutdown(wait=True, cancel_futures=True)
            if len(broken) == 1:
                yield broken[0], died(broken[0])
            else:
                suspects.extend(broken)


def run_dask(tasks: list[T], address: str, fn: Worker[T]
             ) -> Iterator[tuple[T, dict[str, Any]]]:
    try:
        from distributed import Client, as_completed
    except ImportError:  # pragma: no cover - a declared dependency
        raise ConfigError("--cluster needs dask.distributed (pip install 'dask[distributed]')"
                          ) from None
    try:
        client = Client(address, timeout="10s", set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise ConfigError(f"cannot reach the Dask scheduler at {address}: {exc}") from None
    try:
        futures = {client.submit(fn, t, key=f"{t.key()}-{os.getpid()}-{time.time_ns()}",
                                 pure=False): t for t in tasks}
        with client.as_current():  # as_completed finds the client here (not set as default)
            for fut in as_completed(futures):
                t = futures[fut]
                try:
                    res = fut.result()
                except Exception as exc:  # KilledWorker (the worker died, again), lost worker…
                    name = type(exc).__name__
                    msg = DIED if name == "KilledWorker" else f"worker error {name}: {exc}"
                    res = {"ok": False, "error": msg, "worker": "?"}
                yield t, res
    finally:
        client.close()
