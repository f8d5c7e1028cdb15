"""Run independent tasks here or on a Ray cluster, behind one call.

``run_tasks(fn, items, backend=...)`` yields ``(index, fn(items[index]))`` as each task ends
(any order); callers that write files sort by index, so the bytes never depend on the backend
or the worker count. Backends:

- ``local``: ``workers`` spawned processes (serially in this process when ``workers`` is 1),
  one task at a time each; a single item with ``workers`` above 1 still goes to a worker, so
  that it runs with the threads a worker of a larger run gets (its numbers can depend on
  them). A task whose worker process dies (a segfault in a native library, the OOM killer) is
  run again in a fresh worker, up to ``max_retries`` times; one that raises (or exits) fails
  the run at once with its error (:class:`TaskFailed`), the worker's traceback as a note.
- ``ray``: one Ray task per item on a local Ray instance started here with ``workers`` CPUs,
  or on a running cluster (``ray_address``, e.g. ``auto`` or ``10.0.0.5:6379``). A task whose
  worker dies (a crash, a lost node) or that raises is retried ``max_retries`` times; one that
  fails for good fails the run with its error (:class:`TaskFailed`), the others cancelled.

Before the forty-fifth session the local backend was a ``multiprocessing.Pool``, which replaces
a dead worker but loses the task it ran: a loop sweep whose worker segfaulted in libc (one
teleoperation trial of 40) waited for that trial for ever, both cores idle.

Ray stays optional: it is imported only for ``backend="ray"``; without it that backend raises
:class:`BackendUnavailable` saying how to install it. Its usage statistics are switched off
(no network at run time). Results travel back to the driver, so tasks return small records
and write large arrays themselves (to a filesystem every node shares).

``initializer(*initargs)`` runs once per worker process before its first task (a model load,
a thread count): a pool initializer locally, a per-process cache on Ray. ``threads`` (Ray:
per task; local: per worker) pins OpenMP/torch threads and ``LP_NUM_THREADS`` (Mesa's
llvmpipe raster threads), so that tasks do not oversubscribe the cores they were given.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Iterator, Sequence

BACKENDS = ("local", "ray")
RAY_INSTALL_HINT = "pip install 'asap-vision[ray]' (or: pip install 'ray[default]'); `make setup` installs it"


class BackendUnavailable(RuntimeError):
    """The backend asked for cannot run here (Ray not installed, no cluster at the address)."""


class TaskFailed(RuntimeError):
    """A task failed for good (after its retries); ``index`` is its position in ``items``."""

    def __init__(self, index: int, cause: BaseException) -> None:
        super().__init__(f"task {index} failed: {type(cause).__name__}: {cause}")
        self.index, self.cause = index, cause

    def __reduce__(self):
        return TaskFailed, (self.index, self.cause)

    def with_traceback_text(self) -> str:
        """The message and, below it, the worker's traceback (the cause's notes), for a
        command's error output: where in the worker it failed."""
        notes = getattr(self.cause, "__notes__", None) or []
        return "\n".join([str(self), *notes])


def thread_env(threads: int) -> dict[str, str]:
    """Environment variables that pin a process to ``threads`` compute threads."""
    n = str(max(1, int(threads)))
    return {"OMP_NUM_THREADS": n, "MKL_NUM_THREADS": n, "OPENBLAS_NUM_THREADS": n, "LP_NUM_THREADS": n,
            "RAY_USAGE_STATS_ENABLED": "0"}


def threads_per_task(backend: str, workers: int, threads: int | None = None) -> int | None:
    """The compute threads each task of :func:`run_tasks` gets: ``threads`` if given, else 1 on
    Ray and the cores shared out among local workers; None for one local worker (this process,
    its threads left as they are)."""
    if threads:
        return threads
    if backend == "ray":
        return 1
    return max(1, (os.cpu_count() or 1) // workers) if workers > 1 else None


def _pin_threads(threads: int) -> None:
    os.environ.update(thread_env(threads))
    # torch reads OMP_NUM_THREADS when imported; one imported already is told (the generator's
    # workers never import it, and should not pay for it here)
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(max(1, int(threads)))


def _local_init(threads: int, initializer, initargs) -> None:
    _pin_threads(threads)
    if initializer is not None:
        initializer(*initargs)


def _portable(exc: BaseException) -> BaseException:
    """``exc`` with its traceback as a note, as it can travel to the parent: itself if it
    survives a pickle round trip (a custom ``__init__`` often does not unpickle), else a
    ``RuntimeError`` naming its type and message."""
    import pickle
    import traceback

    note = "in the worker process:\n" + "".join(traceback.format_exception(exc)).rstrip()
    try:
        exc.add_note(note)
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:
        plain = RuntimeError(f"{type(exc).__name__}: {exc}")
        plain.add_note(note)
        return plain


def _indexed_call(payload):
    fn, i, item = payload
    try:
        return i, True, fn(item)
    except KeyboardInterrupt:
        raise
    except BaseException as exc:     # back to the parent, which names the task (SystemExit too:
        return i, False, _portable(exc)    # a task that exits has failed, not died)


def run_tasks(fn: Callable, items: Sequence, *, backend: str = "local", workers: int = 1,
              ray_address: str | None = None, initializer: Callable | None = None, initargs: tuple = (),
              threads: int | None = None, max_retries: int = 2) -> Iterator[tuple[int, object]]:
    """``(i, fn(items[i]))`` for every item, as each ends. ``fn``, ``items``, ``initializer``
    and ``initargs`` must pickle (module-level functions, plain data).

    Raises:
        ValueError: unknown backend or a worker count below 1.
        BackendUnavailable: ``ray`` without Ray installed, or no cluster at ``ray_address``.
        TaskFailed: a task that failed for good (worker processes: at once; Ray: after
            ``max_retries``). In this process (``local``, one worker) a task's own exception
            propagates as it is.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    items = list(items)
    if backend == "ray":
        yield from _run_ray(fn, items, workers=workers, address=ray_address, initializer=initializer,
                            initargs=initargs, threads=threads_per_task("ray", workers, threads),
                            max_retries=max_retries)
        return
    if workers == 1 or not items:
        if initializer is not None:
            initializer(*initargs)
        for i, item in enumerate(items):
            yield i, fn(item)
        return
    yield from _run_local(fn, items, workers=min(workers, len(items)),
                          threads=threads_per_task("local", workers, threads),
                          initializer=initializer, initargs=initargs, max_retries=max_retries)


# ---------------------------------------------------------------------------- local processes
class WorkerDied(RuntimeError):
    """A worker process ended while it ran a task (a signal or an exit code, no exception)."""


def _worker_main(conn, threads: int, initializer, initargs) -> None:
    """A local worker: its initializer once, then ``(fn, i, item)`` tasks from ``conn`` one at a
    time, each answered ``("result", i, ok, fn(item) or its exception)``, until ``None``. An
    initializer that raises is answered ``("init_failed", exc)`` and ends the worker."""
    try:
        _local_init(threads, initializer, initargs)
    except KeyboardInterrupt:
        raise
    except BaseException as exc:
        conn.send(("init_failed", _portable(exc)))
        return
    while True:
        task = conn.recv()
        if task is None:
            return
        i, ok, out = _indexed_call(task)
        try:
            conn.send(("result", i, ok, out))
        except Exception as exc:         # a result (or an exception) that does not pickle
            conn.send(("result", i, False, RuntimeError(f"its result could not be sent back: {exc}")))


def _run_local(fn, items: list, *, workers: int, threads: int, initializer, initargs,
               max_retries: int) -> Iterator[tuple[int, object]]:
    """``workers`` spawned processes, each given the next task when it is free; a worker that
    dies is replaced and its task run again (``max_retries`` times at most)."""
    import multiprocessing as mp
    from multiprocessing.connection import wait

    ctx = mp.get_context("spawn")
    todo = list(range(len(items)))           # task indices not yet sent, in order
    retries = [0] * len(items)
    running: dict = {}                        # worker process -> (its connection, task index or None)

    def start_worker():
        parent, child = ctx.Pipe()
        # the thread variables must be in a worker's environment when it starts: OpenBLAS and
        # OpenMP read them once, when numpy or torch loads, which unpickling the initializer
        # already does (a Ray worker gets them from its runtime_env the same way)
        saved = {k: os.environ.get(k) for k in thread_env(threads)}
        os.environ.update(thread_env(threads))
        try:
            proc = ctx.Process(target=_worker_main, args=(child, threads, initializer, initargs), daemon=True)
            proc.start()
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
        child.close()
        running[proc] = (parent, None)
        return proc

    def give_work(proc) -> None:
        """The next task to ``proc``, if any; one that cannot be sent (the worker has just
        ended) stays first in line, and the worker's sentinel has it replaced."""
        conn, _ = running[proc]
        running[proc] = (conn, None)
        if todo and proc.is_alive():
            i = todo.pop(0)
            try:
                conn.send((fn, i, items[i]))
            except OSError:
                todo.insert(0, i)
                return
            running[proc] = (conn, i)

    def reap(proc) -> None:
        """``proc`` ended: run its task again in a fresh worker, or fail the run."""
        conn, i = running.pop(proc)
        conn.close()
        proc.join()
        if i is not None:
            if retries[i] >= max_retries:
                raise TaskFailed(i, WorkerDied(f"its worker process died (exit code {proc.exitcode}) "
                                               f"{retries[i] + 1} time(s)"))
            retries[i] += 1
            todo.insert(0, i)
        if todo:
            give_work(start_worker())

    try:
        for _ in range(workers):
            start_worker()
        for proc in list(running):
            give_work(proc)
        left = len(items)
        while left:
            by_handle = {}
            for proc, (conn, _) in running.items():
                by_handle[conn] = proc
                by_handle[proc.sentinel] = proc
            # the timeout: a process the task forked may hold the worker's pipe and sentinel
            # open after the worker died, so that neither wakes us; its exit code still tells
            ready = list(dict.fromkeys(by_handle[h] for h in wait(list(by_handle), timeout=5)))
            ready += [p for p in running if p.exitcode is not None and p not in ready]
            for proc in ready:
                if proc not in running:
                    continue                  # reaped already
                conn, _ = running[proc]
                msg = None
                if conn.poll():               # what it sent before it ended comes first
                    try:
                        msg = conn.recv()
                    except (EOFError, OSError):
                        msg = None
                    except Exception as exc:  # it came, and does not unpickle here (a result's class)
                        i = running[proc][1]
                        why = RuntimeError(f"what its worker sent back could not be read: {type(exc).__name__}: {exc}")
                        if i is None:
                            raise why from exc
                        raise TaskFailed(i, why) from exc
                if msg is None:               # it ended (its connection closed, or its sentinel)
                    proc.join(timeout=1)
                    if not proc.is_alive():
                        reap(proc)
                    continue
                if msg[0] == "init_failed":
                    if not isinstance(msg[1], Exception):   # SystemExit: not this process's exit code
                        raise RuntimeError(f"a worker's initializer raised {type(msg[1]).__name__}: {msg[1]}")
                    raise msg[1]
                _, i, ok, out = msg
                if not ok:
                    raise TaskFailed(i, out) from out
                left -= 1
                give_work(proc)
                yield i, out
    finally:
        for proc, (conn, _) in running.items():
            try:
                conn.send(None)
            except (OSError, ValueError):
                pass
            conn.close()
        for proc in running:
            proc.join(timeout=0.5)
            if proc.is_alive():
                proc.terminate()
                proc.join(timeout=5)
            if proc.is_alive():              # one that ignores SIGTERM
                proc.kill()
                proc.join()


# ---------------------------------------------------------------------------- Ray
_RAY_INITIALISED: set = set()      # per Ray worker process: initializers already run


def _ray_call(fn, item, threads: int, initializer, initargs):
    """Body of one Ray task: pin the threads, run the process's initializer once, call ``fn``."""
    key = (initializer, tuple(initargs)) if initializer is not None else None
    if ("threads", threads) not in _RAY_INITIALISED:
        _pin_threads(threads)
        _RAY_INITIALISED.add(("threads", threads))
    if key is not None and key not in _RAY_INITIALISED:
        initializer(*initargs)
        _RAY_INITIALISED.add(key)
    return fn(item)


def import_ray():
    """The ``ray`` module, usage statistics off; :class:`BackendUnavailable` if not installed."""
    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
    try:
        import ray
    except ImportError as exc:
        raise BackendUnavailable(f"--backend ray needs Ray, which is not installed: {RAY_INSTALL_HINT}") from exc
    return ray


def start_ray(*, workers: int, address: str | None, threads: int = 1):
    """Connect to the cluster at ``address``, or start a local instance with ``workers`` CPUs.
    Returns (ray, started_here)."""
    ray = import_ray()
    if ray.is_initialized():
        return ray, False
    env = {"env_vars": {**thread_env(threads), **{k: os.environ[k] for k in ("MUJOCO_GL", "PYOPENGL_PLATFORM",
                                                                                 "YOLO_OFFLINE", "YOLO_CONFIG_DIR")
                                                 if k in os.environ}}}
    kwargs = dict(include_dashboard=False, log_to_driver=True, runtime_env=env, logging_level="ERROR")
    if address:
        _check_reachable(address)
    try:
        if address:
            ray.init(address=address, **kwargs)
        else:
            ray.init(num_cpus=workers, **kwargs)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        where = f"the Ray cluster at {address!r}" if address else "a local Ray instance"
        raise BackendUnavailable(f"cannot start or reach {where}: {exc}") from exc
    return ray, True


def _check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """Fail fast on a ``HOST:PORT`` (or ``ray://HOST:PORT``) nobody listens on: Ray itself keeps
    retrying such an address for minutes. ``auto`` is left to Ray (it fails at once)."""
    import socket

    hostport = address.split("://", 1)[-1]
    if ":" not in hostport:
        return
    host, _, port = hostport.rpartition(":")
    try:
        with socket.create_connection((host, int(port)), timeout=timeout_s):
            pass
    except (OSError, ValueError) as exc:
        raise BackendUnavailable(f"no Ray cluster answers at {address!r} ({exc}); start one with "
                                 "`ray start --head` and pass the address it prints") from exc


def _run_ray(fn, items, *, workers, address, initializer, initargs, threads, max_retries):
    ray, started_here = start_ray(workers=workers, address=address, threads=threads)
    remote = ray.remote(num_cpus=threads, max_retries=max_retries, retry_exceptions=True)(_ray_call)
    refs: dict = {}
    pending: list = []
    try:
        for i, item in enumerate(items):
            refs[remote.remote(fn, item, threads, initializer, tuple(initargs))] = i
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            ref = done[0]
            try:
                out = ray.get(ref)
            except Exception as exc:
                cause = getattr(exc, "cause", None) or exc
                raise TaskFailed(refs[ref], cause) from exc
            yield refs[ref], out
    finally:
        for ref in pending:           # a failure or an interrupt: the rest are not wanted
            try:
                ray.cancel(ref, force=True)
            except Exception:         # already finished or gone: nothing to cancel
                pass
        if started_here:
            ray.shutdown()
