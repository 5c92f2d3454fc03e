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
import ctypes
import logging
import multiprocessing
import os
import signal
import sys

from tubempc.errors import require

DEFAULT_THREADS = 1
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                    "NUMEXPR_NUM_THREADS", "VECLIB_MAXIMUM_THREADS", "NUMBA_NUM_THREADS")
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


def stop_pool(pool: concurrent.futures.ProcessPoolExecutor) -> None:
    """Cancel the queued tasks of `pool` and kill its workers at once (an interrupted run must
    not go on computing what nobody will read)."""
    processes = list((pool._processes or {}).values())  # no public handle
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        process.kill()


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
