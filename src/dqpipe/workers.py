"""Jobs run in this process or by a pool of worker processes, with the same results, and quiet on Ctrl-C.

:func:`job_executor` gives a ``submit(job) -> Future``. A *runner* is a picklable callable ``runner(job) -> result``;
each worker gets its own copy (built once, in the worker, so it may load what it needs there). Workers are forked
by a fork server that imported ``preload`` once: none re-imports torch, and none inherits a thread pool or a
PyBullet client (the server only imported them; forking a process that has run torch's OpenMP threads is unsafe).
A Ctrl-C ends the workers at once and quietly; the main process gets the ``KeyboardInterrupt``, alone. The workers
and their fork server end with the process that started them, however it ends.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import multiprocessing
import os
import select
import signal
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from multiprocessing import forkserver
from typing import Any

Submit = Callable[[Any], concurrent.futures.Future]

# The pid of the process that starts the fork server, in the server's environment (dqpipe.fork_server_guard).
FORK_SERVER_OWNER_ENV = "DQPIPE_FORK_SERVER_OWNER"


def worker_count(workers: int, jobs: int) -> int:
    """A worker-count setting (0: one per CPU this process may use) for ``jobs`` jobs: at least 1, at most ``jobs``."""
    if workers == 0:
        workers = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(workers, jobs))


@contextlib.contextmanager
def job_executor(runner: Callable[[Any], Any], workers: int, preload: Sequence[str] = ()) -> Iterator[Submit]:
    """``submit(job) -> Future`` of ``runner(job)``: at once in this process for 1 worker, else in a pool of
    ``workers`` processes forked by a fork server that imported ``preload``. On an error or an interrupt the
    jobs not yet started are dropped."""
    if workers == 1:
        yield _submit_here(runner)
        return
    context = start_fork_server(preload)
    pool = concurrent.futures.ProcessPoolExecutor(max_workers=workers, mp_context=context,
                                                  initializer=_start_worker, initargs=(runner, os.getpid()))

    def submit(job: Any) -> concurrent.futures.Future:
        with _ctrl_c_held():  # a submit may start a worker: cut short, its process would be lost to the shutdown
            return pool.submit(_run_in_worker, job)

    try:
        yield submit
    except BaseException:
        # Waiting for the workers (which a Ctrl-C ended too): not waiting would pull the queues away from a worker
        # still starting, which then prints a traceback.
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    pool.shutdown(wait=True)


def start_fork_server(preload: Sequence[str] = ()) -> multiprocessing.context.BaseContext:
    """Start the fork server (if it is not running) that imports ``preload`` before it forks the workers; returns its
    context. It imports them in the background: started early (a training stage, before its first validation
    round), its imports overlap the caller's work instead of delaying the first pool."""
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(["dqpipe.fork_server_guard", *preload])
    _start_fork_server_deaf_to_ctrl_c()
    return context


def _submit_here(runner: Callable[[Any], Any]) -> Submit:
    def submit(job: Any) -> concurrent.futures.Future:
        future: concurrent.futures.Future = concurrent.futures.Future()
        future.set_result(runner(job))
        return future

    return submit


_WORKER_RUNNER: Callable[[Any], Any] | None = None


def _start_worker(runner: Callable[[Any], Any], owner: int) -> None:
    global _WORKER_RUNNER
    # A Ctrl-C ends a worker at once and quietly: the main process reports it.
    signal.signal(signal.SIGINT, lambda signum, frame: os._exit(130))
    _end_with(owner)
    _WORKER_RUNNER = runner


def _end_with(owner: int) -> None:
    """End this worker when the process ``owner`` (the pool's) ends, however it ends. A worker holds both ends of its
    job queue, so a pool whose process was killed (SIGTERM, SIGKILL, the OOM killer) never closes it: the worker,
    and the fork server it keeps alive, would wait for ever, holding memory and the owner's stdout."""
    try:
        handle = os.pidfd_open(owner)
    except (AttributeError, OSError):  # no pidfd (not Linux 5.3+): poll the owner's pid instead
        handle = None
    if handle is None and not _alive(owner):
        os._exit(1)

    def watch() -> None:
        if handle is not None:
            select.select([handle], [], [])  # readable once the owner has ended
        else:
            while _alive(owner):
                time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, name="end-with-owner", daemon=True).start()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _run_in_worker(job: Any) -> Any:
    assert _WORKER_RUNNER is not None, "_start_worker runs first in every worker"
    return _WORKER_RUNNER(job)


def _start_fork_server_deaf_to_ctrl_c() -> None:
    """Start the fork server with SIGINT ignored, which it and the workers it forks inherit until they set their
    own handler: a Ctrl-C while it imports, or while a worker starts, would print their tracebacks. It is told this
    process's pid, to end with it (dqpipe.fork_server_guard)."""
    with _owner_in_environment(), _sigint_ignored():
        forkserver.ensure_running()


@contextlib.contextmanager
def _sigint_ignored() -> Iterator[None]:
    """SIGINT ignored inside, in the main thread (only it may change a signal's handler; elsewhere: unchanged)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


@contextlib.contextmanager
def _owner_in_environment() -> Iterator[None]:
    """This process's pid in the environment of what it starts inside, and in no other's."""
    before = os.environ.get(FORK_SERVER_OWNER_ENV)
    os.environ[FORK_SERVER_OWNER_ENV] = str(os.getpid())
    try:
        yield
    finally:
        if before is None:
            del os.environ[FORK_SERVER_OWNER_ENV]
        else:
            os.environ[FORK_SERVER_OWNER_ENV] = before


@contextlib.contextmanager
def _ctrl_c_held() -> Iterator[None]:
    """A Ctrl-C inside is held until the block ends, then given to the handler SIGINT had (Python's raises
    ``KeyboardInterrupt``; a training run's asks it to stop after a checkpoint). In the main thread only: elsewhere
    signals never land."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: caught.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if caught:
        if callable(previous):
            previous(signal.SIGINT, None)
        elif previous != signal.SIG_IGN:
            raise KeyboardInterrupt
