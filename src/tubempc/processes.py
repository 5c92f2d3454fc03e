"""Threads and worker processes: one BLAS/OpenMP thread per process unless told otherwise, and
pool workers that die with their parent and exit on SIGTERM.

On two cores beside one other CPU-bound process, a process whose numerical libraries start a
thread per core spends most of its time waiting for its own threads (docs/benchmarks.md: a
training epoch 10-40x slower, a controller step's p99 ten times longer); one thread per process
runs at the speed of the core it gets. The limit is set in the environment before the libraries
load (the CLI does so before any numerical import) and, where they have already loaded, through
threadpoolctl and torch. Imports nothing numerical at module level.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import ctypes
import logging
import multiprocessing
import multiprocessing.connection
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator

from tubempc.errors import require

DEFAULT_THREADS = 1
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                    "NUMEXPR_NUM_THREADS", "VECLIB_MAXIMUM_THREADS", "NUMBA_NUM_THREADS")
STOP_TIMEOUT = 5.0  # [s] for killed workers to be gone
_PR_SET_PDEATHSIG = 1  # prctl(2) option: the signal a process gets when its parent dies

log = logging.getLogger(__name__)


def set_threads(threads: int) -> None:
    """Limit every numerical library of this process and of the processes it starts to
    `threads` threads: the environment for libraries not yet loaded and for children,
    threadpoolctl (OpenBLAS, MKL, OpenMP) and torch for those already loaded."""
    require(isinstance(threads, int) and threads >= 1, "threads",
            f"must be a positive integer, got {threads!r}")
    for name in THREAD_VARIABLES:
        os.environ[name] = str(threads)
    if any(m in sys.modules for m in ("numpy", "scipy", "torch")):
        from threadpoolctl import threadpool_limits

        threadpool_limits(limits=threads)  # applied at once; kept for the process's life
    torch = sys.modules.get("torch")
    if torch is not None and torch.get_num_threads() != threads:
        torch.set_num_threads(threads)


def configured_threads() -> int:
    """The thread count this process runs with (`set_threads`; else OMP_NUM_THREADS; else
    the default, one)."""
    text = os.environ.get("OMP_NUM_THREADS", "")
    return int(text) if text.isdigit() and int(text) >= 1 else DEFAULT_THREADS


def thread_environment() -> dict[str, str]:
    """The environment that gives a worker started elsewhere (a Ray task) this process's
    thread count."""
    return {name: str(configured_threads()) for name in THREAD_VARIABLES}


def process_pool(workers: int) -> concurrent.futures.ProcessPoolExecutor:
    """A fork pool of `workers` processes, each with this process's thread count, dying with
    this process whatever kills it (Linux: prctl PDEATHSIG) and exiting on SIGTERM.
    Fork: it works from scripts without a `__main__` guard; the workers never use torch."""
    ctx = multiprocessing.get_context("fork")
    return concurrent.futures.ProcessPoolExecutor(
        workers, mp_context=ctx, initializer=_init_worker,
        initargs=(os.getpid(), configured_threads()))


@contextlib.contextmanager
def worker_pool(workers: int) -> Iterator[concurrent.futures.ProcessPoolExecutor]:
    """`process_pool(workers)` for the block: whatever leaves it early (Ctrl-C, SIGTERM, a
    failed task, a generator closed before its end) stops the pool first (`stop_pool`), so
    that leaving never waits for the queued tasks, the submissions included."""
    pool = process_pool(workers)
    try:
        yield pool
    except BaseException:
        stop_pool(pool)
        raise
    finally:
        pool.shutdown(wait=True)


_KEPT: list[tuple[int, tuple[object, ...], concurrent.futures.ProcessPoolExecutor]] = []


@contextlib.contextmanager
def kept_pool(workers: int, token: object, start: Callable[[], None] | None = None
              ) -> Iterator[concurrent.futures.ProcessPoolExecutor]:
    """`worker_pool(workers)`, kept after the block for this process's next block with the
    same workers, thread count and `token` (compared with ==: what the workers inherited at
    their fork and must still hold), whose workers still have what they built (a warm pool,
    as Ray's long-lived workers are); otherwise a new one, `start()` called first (before its
    workers fork). One pool is kept at a time: a new one shuts the old one down. Whatever
    leaves the block early stops the pool and drops it; at exit the kept workers are ended
    (concurrent.futures joins them) or die with this process (PDEATHSIG)."""
    key = (workers, configured_threads(), token)
    pool = None
    if _KEPT:
        pid, old_key, old = _KEPT.pop()
        broken = getattr(old, "_broken", False) or getattr(old, "_shutdown_thread", False)
        if pid != os.getpid():
            pass  # a fork of the process that kept it: not ours to use or to stop
        elif old_key == key and not broken:
            pool = old
        else:
            old.shutdown(wait=True)
    if pool is None:
        if start is not None:
            start()
        pool = process_pool(workers)
    try:
        yield pool
    except BaseException:
        stop_pool(pool)
        raise
    _KEPT.append((os.getpid(), key, pool))


def stop_pool(pool: concurrent.futures.ProcessPoolExecutor) -> None:
    """Cancel the queued tasks of `pool` and kill its workers at once (an interrupted run must
    not go on computing what nobody will read).

    A worker killed while it was sending its result leaves part of a message in the result
    pipe (a 60 kB episode goes in two writes, and waits for the reader when the pipe is
    full); the pool's thread, reading it, would wait for the rest for ever, and this process's
    exit would wait for that thread (issue 33: `collect` did not exit after Ctrl-C, one run in
    six under load). Once the workers are dead this process holds the pipe's last write end:
    closing it ends the read (end of file), the pool counts as broken, its thread finishes.
    That thread is then waited for: finishing, it closes its wake-up pipe, which Python's exit
    would otherwise write to while the thread closes it (CPython 3.11's concurrent.futures
    race: "OSError: [Errno 9] Bad file descriptor" printed after "tubempc: interrupted")."""
    processes = list((pool._processes or {}).values())  # no public handle
    results = pool._result_queue  # shutdown() drops the pool's references
    # (to these three; typeshed calls this thread a _ThreadWakeup)
    thread: threading.Thread | None = getattr(pool, "_executor_manager_thread", None)
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        process.kill()
    left = [p.sentinel for p in processes]
    deadline = time.monotonic() + STOP_TIMEOUT
    while left and (remaining := deadline - time.monotonic()) > 0:  # `wait` returns when any
        ready = multiprocessing.connection.wait(left, timeout=remaining)  # is ready, not all
        left = [s for s in left if s not in ready]
    writer = getattr(results, "_writer", None)  # no public handle either
    if writer is not None and not left:
        writer.close()
    if thread is not None:
        thread.join(timeout=STOP_TIMEOUT)


def _init_worker(parent_pid: int, threads: int) -> None:
    """A pool worker's start: die with the parent, SIGTERM back to its default (the parent's
    handler turns it into an exception the pool's loop would survive), Ctrl-C left to the
    parent (which stops the pool), the parent's thread count."""
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _die_with_parent(parent_pid)
    set_threads(threads)


def _die_with_parent(parent_pid: int) -> None:
    """SIGKILL to this process when its parent dies (Linux); if the parent is already gone
    (it died before this call), exit now."""
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) != 0:
            log.warning("prctl(PR_SET_PDEATHSIG) failed (errno %d): this worker may outlive "
                        "its parent", ctypes.get_errno())
    if os.getppid() != parent_pid:
        os._exit(1)
