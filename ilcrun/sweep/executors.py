"""Where the chunks of a sweep run: this machine (default) or a Dask distributed cluster.

Both executors take a list of :class:`ilcrun.sweep.Chunk` and yield point records as chunks finish;
``on_progress(delta)`` receives fractional points (rollout rounds) when the executor can report them.

* :class:`LocalExecutor`: ``workers`` processes (default: this machine's cores) from a spawn-context
  process pool, one chunk per task; with one worker or one chunk it runs in this process. Fine-grained
  progress comes back over a queue given to each worker when it starts.
* :class:`DaskExecutor`: ``distributed.Client(address)``; each chunk is one task calling
  :func:`ilcrun.sweep.run_chunk` (workers need only ilcrun installed; the URDF text travels with the chunk).
  Progress is per finished chunk.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import multiprocessing as mp
import os
import queue as _queue
import signal
import threading
from concurrent.futures.process import BrokenProcessPool
from typing import Callable, Iterator, Protocol

from ilcrun.errors import IlcrunError
from ilcrun.sweep.work import Chunk, run_chunk


class WorkerLostError(IlcrunError):
    """A worker process (local pool or Dask) died while it simulated a chunk; the chunk's points are not finished."""


class Executor(Protocol):
    """Where a sweep's chunks run. ``workers``: how many chunks can run at once; ``shares_disk``: the workers write
    their finished trials into the sweep's run folder themselves (else the client writes what comes back);
    ``run`` yields point records as chunks finish, ``on_progress(delta)`` gets fractional points when known;
    ``close`` releases the workers."""

    workers: int
    shares_disk: bool

    def run(self, chunks: list[Chunk], on_progress: Callable[[float], None] | None = None) -> Iterator[dict]: ...

    def workers_for(self, work: int) -> int:
        """How many workers a sweep of ``work`` point-samples will really use (it sizes the chunks)."""
        ...

    def close(self) -> None: ...


#: address schemes of Dask distributed's communication layer
DASK_SCHEMES = ("tcp", "tls", "inproc", "ucx", "ws", "wss")


_QUEUE = None  # a worker's progress queue, set once when the worker starts (not sent with every chunk)


def _init_worker(q) -> None:
    """A worker's start: its progress queue; SIGINT and SIGTERM ignored. Ctrl-C at a terminal, ``timeout``, Slurm and
    systemd signal the whole process group; the sweep's main process answers for all (it keeps what the workers
    finished and ends them), a worker that also stopped on its own would print a traceback or look like a lost one."""
    global _QUEUE
    _QUEUE = q
    for s in _STOP:
        signal.signal(s, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, _STOP)  # blocked since the worker started (_workers_start_deaf)


_STOP = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


@contextlib.contextmanager
def _workers_start_deaf() -> Iterator[None]:
    """SIGINT and SIGTERM blocked in this (the main) thread while the pool starts its workers: a process inherits the
    mask, so a Ctrl-C or SIGTERM to the process group while a worker starts (imports, before :func:`_init_worker`
    ignores them) stays pending there and is discarded, instead of a KeyboardInterrupt traceback from the worker's
    imports or a worker killed before it ran. This process takes its own signal when the block ends (a blocked
    signal stays pending, nothing is lost)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, _STOP)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _run_with_queue(chunk: Chunk) -> list[dict]:
    q = _QUEUE

    def report(delta: float) -> None:
        nonlocal q
        if q is None:
            return
        try:
            q.put(delta)
        except Exception:  # noqa: BLE001 - the progress queue's process is gone: keep simulating, report nothing
            q = None

    return run_chunk(chunk, progress=report if q is not None else None)


#: below this many point-samples (points x rollouts x samples) a default local sweep runs in this process:
#: starting worker processes (spawn, imports) costs more than a second worker saves (about 8 s of work on one core)
MIN_POOL_WORK = 2_000_000


class LocalExecutor:
    """``workers`` processes; ``workers=None``: the number of cores, or this process alone for a small sweep."""

    shares_disk = True  # the workers write their finished trials and points into the sweep's run folder

    def __init__(self, workers: int | None = None):
        self.auto = workers is None
        self.min_pool_work = MIN_POOL_WORK
        self.workers = max(1, int(workers or os.cpu_count() or 1))

    def workers_for(self, work: int) -> int:
        """1 (this process) for a small sweep with the default worker count (below :data:`MIN_POOL_WORK`
        point-samples: starting processes costs more than they save), else ``workers``."""
        return 1 if self.auto and work < self.min_pool_work else self.workers

    def close(self) -> None:
        """Nothing to release: the pool lives only while :meth:`run` runs."""

    def run(self, chunks: list[Chunk], on_progress: Callable[[float], None] | None = None) -> Iterator[dict]:
        if len(chunks) <= 1 or self.workers_for(sum(pt.work for ch in chunks for pt in ch.points)) == 1:
            for ch in chunks:
                yield from run_chunk(ch, progress=on_progress)
            return
        ctx = mp.get_context("spawn")
        # a plain queue handed to each worker when it starts (no manager process that a killed sweep would orphan)
        q = ctx.Queue() if on_progress else None
        with _single_threaded_blas():
            with cf.ProcessPoolExecutor(max_workers=min(self.workers, len(chunks)), mp_context=ctx,
                                        initializer=_init_worker, initargs=(q,)) as pool:
                futs: set = set()
                try:
                    with _workers_start_deaf():
                        futs = {pool.submit(_run_with_queue, ch) for ch in chunks}  # the workers start here
                    while futs:
                        done, futs = cf.wait(futs, timeout=0.2, return_when=cf.FIRST_COMPLETED)
                        _drain(q, on_progress)
                        for fu in done:
                            try:
                                recs = fu.result()
                            except BrokenProcessPool:
                                raise WorkerLostError(
                                    "a sweep worker process died (killed, or out of memory) while "
                                    "simulating a chunk of points"
                                ) from None
                            except IlcrunError:
                                raise
                            except Exception as exc:  # noqa: BLE001 - one line; --debug shows the worker's traceback
                                why = " ".join(f"{exc.__class__.__name__}: {exc}".split())[:300]
                                raise WorkerLostError(
                                    f"a sweep worker failed while simulating a chunk of points ({why})"
                                ) from exc
                            yield from recs
                    _drain(q, on_progress)
                except BaseException:
                    # interrupted: stop at once. The workers' finished trials and points are already durable pieces
                    # of the run folder; waiting for the running chunks would take as long as a chunk (many seconds)
                    _quiet_pool_manager()
                    for fu in futs:
                        fu.cancel()
                    for proc in list((getattr(pool, "_processes", None) or {}).values()):
                        with contextlib.suppress(Exception):
                            proc.kill()
                    raise  # the pool's shutdown then only joins dead processes


def _quiet_pool_manager() -> None:
    """After an interrupt the pool's manager thread may still try to set a result on a future this process has
    cancelled (the killed workers' chunks): CPython 3.11's concurrent.futures then raises InvalidStateError in that
    thread and prints its traceback ("Exception in thread ... CANCELLED: <Future ...>") before the sweep's one
    line. That exception (only that one, only in a thread) is not printed: the process is ending on the interrupt."""
    import threading

    previous = threading.excepthook
    if getattr(previous, "_ilcrun_quiet", False):
        return

    def hook(args) -> None:
        if args.exc_type is not None and issubclass(args.exc_type, cf.InvalidStateError):
            return
        previous(args)

    hook._ilcrun_quiet = True  # type: ignore[attr-defined]
    threading.excepthook = hook


@contextlib.contextmanager
def _single_threaded_blas():
    """Worker processes inherit one BLAS/OpenMP thread each (the cores are shared out as processes), unless set."""
    names = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
    old = {k: os.environ.get(k) for k in names}
    for k in names:
        os.environ.setdefault(k, "1")
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)


def _drain(q, on_progress) -> None:
    if q is None or on_progress is None:
        return
    total = 0.0
    while True:
        try:
            total += q.get_nowait()
        except (_queue.Empty, EOFError, OSError):
            break
    if total:
        on_progress(total)


class DaskExecutor:
    """Chunks as tasks of a Dask distributed cluster (``workers``: the cluster's threads)."""

    shares_disk = False  # workers may run elsewhere: finished points come back to the client, which writes them

    def __init__(self, address: str, timeout: float = 20.0):
        try:
            from distributed import Client
        except ImportError:
            raise IlcrunError("--scheduler needs dask distributed: pip install 'ilcrun[dask]'") from None
        scheme, sep, rest = address.partition("://")
        if not sep or scheme not in DASK_SCHEMES or not rest.strip():
            raise IlcrunError(
                f"--scheduler {address!r}: not a Dask scheduler address; expected SCHEME://HOST:PORT with "
                f"SCHEME one of {', '.join(DASK_SCHEMES)} (e.g. tcp://127.0.0.1:8786)"
            )
        try:
            self.client = Client(address, timeout=timeout)
        except Exception as exc:  # noqa: BLE001 - OSError, TimeoutError, ValueError (bad host or port), ...
            why = " ".join(f"{exc.__class__.__name__}: {exc}".split())
            raise IlcrunError(f"--scheduler {address}: cannot connect to the Dask scheduler ({why[:300]})") from None
        info = self.client.scheduler_info()
        self.workers = max(1, sum(int(w.get("nthreads", 1)) for w in info.get("workers", {}).values()))
        self.address = address

    def workers_for(self, work: int) -> int:
        return self.workers

    def run(self, chunks: list[Chunk], on_progress: Callable[[float], None] | None = None) -> Iterator[dict]:
        from distributed import as_completed

        futs = self.client.map(run_chunk, chunks, pure=False)
        try:
            for fu in as_completed(futs):
                try:
                    recs = fu.result()
                except IlcrunError:
                    raise
                except Exception as exc:  # noqa: BLE001 - KilledWorker, a lost connection, ...
                    name = exc.__class__.__name__
                    if name in (
                        "KilledWorker",
                        "CommClosedError",
                        "FutureCancelledError",
                        "CancelledError",
                    ) or isinstance(exc, OSError):
                        raise WorkerLostError(f"--scheduler {self.address}: a chunk of points was lost ({name}: "
                                              f"{' '.join(str(exc).split())[:200]})") from None
                    raise
                if on_progress:
                    on_progress(float(len(recs)))
                yield from recs
        except BaseException:
            self.client.cancel(futs)
            raise

    def close(self) -> None:
        self.client.close()
