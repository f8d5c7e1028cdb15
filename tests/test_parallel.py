"""The scale-out backends (common.parallel): local processes and Ray give the same results and
the same bytes; Ray retries a task whose worker died and fails the run, naming the task, when a
task fails for good; the core never imports Ray."""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np  # noqa: F401  (loaded by unpickling _ready, as the sweep's initializer loads it)
import pytest
import ray          # the [ray] extra, which `make setup` installs

from common.parallel import BackendUnavailable, TaskFailed, run_tasks


def _square(x: int) -> int:
    return x * x


def _fails_on_three(x: int) -> int:
    if x == 3:
        raise ValueError(f"item {x} is bad")
    return x


def _dies_once(marker: str) -> str:
    """Kills its worker process the first time (a crash, not an exception), then succeeds."""
    m = Path(marker)
    if not m.exists():
        m.write_text("died once")
        os._exit(1)
    return "survived"


def _ready() -> None:
    """A worker initializer from a module that imports numpy (as ``pipeline.loop.sweep._init``)."""


def _threads(_) -> tuple[str, int, int]:
    """(OMP_NUM_THREADS, torch's threads, numpy's BLAS threads) in the worker running the task."""
    import numpy  # noqa: F401  (loaded before the check, as any task's imports would)
    import threadpoolctl
    import torch

    blas = max(i["num_threads"] for i in threadpoolctl.threadpool_info())
    return os.environ.get("OMP_NUM_THREADS", ""), torch.get_num_threads(), blas


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray instance (2 CPUs) for the module; run_tasks finds it and leaves it running."""
    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
    # the tasks below are this module's functions: Ray's workers must be able to import it
    path = os.pathsep.join(p for p in (str(Path(__file__).parent), os.environ.get("PYTHONPATH", "")) if p)
    ray.init(num_cpus=2, include_dashboard=False, logging_level="ERROR", runtime_env={"env_vars": {"PYTHONPATH": path}})
    yield ray
    ray.shutdown()


def test_local_and_ray_backends_return_every_result_with_its_index(local_ray):
    want = {i: i * i for i in range(7)}
    assert dict(run_tasks(_square, range(7))) == want
    assert dict(run_tasks(_square, range(7), workers=2)) == want
    assert dict(run_tasks(_square, range(7), backend="ray", workers=2)) == want


def test_a_failing_task_fails_the_run_and_names_itself(local_ray):
    with pytest.raises(TaskFailed, match=r"task 3 failed: ValueError: item 3 is bad") as info:
        list(run_tasks(_fails_on_three, range(6), workers=2))
    assert info.value.index == 3
    with pytest.raises(TaskFailed, match=r"task 3 failed.*item 3 is bad") as info:
        list(run_tasks(_fails_on_three, range(6), backend="ray", max_retries=1))
    assert info.value.index == 3
    with pytest.raises(ValueError, match="item 3 is bad"):           # in this process: the task's own error
        list(run_tasks(_fails_on_three, range(6)))


def test_ray_retries_a_task_whose_worker_died(local_ray, tmp_path):
    marker = tmp_path / "died"
    assert list(run_tasks(_dies_once, [str(marker)], backend="ray", max_retries=2)) == [(0, "survived")]
    assert marker.read_text() == "died once"
    marker.unlink()
    with pytest.raises(TaskFailed, match="task 0 failed"):           # no retries left: the crash fails the run
        list(run_tasks(_dies_once, [str(marker)], backend="ray", max_retries=0))


def test_workers_and_ray_tasks_get_the_threads_they_were_given(local_ray):
    # numpy's BLAS reads its thread count once, at import: a worker that imported numpy before
    # being told (unpickling its task) would keep all cores and round differently from Ray's
    for backend in ("local", "ray"):
        got = [r for _, r in run_tasks(_threads, range(2), backend=backend, workers=2, threads=1, initializer=_ready)]
        assert got == [("1", 1, 1), ("1", 1, 1)], backend


@pytest.mark.slow
def test_loop_trials_on_ray_give_the_local_results(local_ray):
    """Two short trials (capped at 12 s of world time: the first transfer under way, some
    surgemes executed) on the world's truth: every field of the records but the wall time."""
    from pipeline.loop.sweep import run_sweep, sweep_tasks
    from pipeline.loop.trial import LoopConfig

    base = LoopConfig(transfers=1, cap_s=12.0, vision_latency_s=0.5, turbulence=0.0)
    tasks = sweep_tasks(base, modes=("asap",), delays=(0.0, 0.5), trials=1, seed=41)
    local = run_sweep(tasks, perception="truth")
    on_ray = run_sweep(tasks, perception="truth", backend="ray")

    def same(r):
        return {k: v for k, v in r.items() if k != "wall_s"}

    assert [same(r) for r in on_ray] == [same(r) for r in local]
    assert [r["delay_s"] for r in local] == [0.0, 0.5]
    assert all(r["details"]["surgemes_executed"] >= 2 for r in local), [r["details"]["commands"] for r in local]


def test_bad_backend_arguments_are_named():
    with pytest.raises(ValueError, match="backend must be one of"):
        list(run_tasks(_square, [1], backend="dask"))
    with pytest.raises(ValueError, match="workers must be at least 1"):
        list(run_tasks(_square, [1], workers=0))


def test_an_unreachable_cluster_is_a_clear_error():
    if ray.is_initialized():
        ray.shutdown()
    with pytest.raises(BackendUnavailable, match="127.0.0.1:1"):
        list(run_tasks(_square, [1], backend="ray", ray_address="127.0.0.1:1"))


def test_without_ray_the_ray_backend_says_how_to_install_it(tmp_path):
    code = ("import sys; sys.modules['ray'] = None; from pipeline.cli.main import main; "
            f"sys.exit(main(['generate', 'peg', '--frames', '1', '--out', {str(tmp_path / 'd')!r}, '--backend', 'ray']))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 2, out.stderr
    assert "needs Ray, which is not installed" in out.stderr and "pip install" in out.stderr
    assert not (tmp_path / "d").exists()


def test_the_core_does_not_import_ray():
    code = ("import sys; import synthetic.generate, pipeline.loop.sweep, pipeline.cli.main, common.parallel; "
            "print('ray' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


@pytest.mark.slow
def test_a_dataset_is_the_same_bytes_locally_and_on_ray_with_1_or_4_workers(tmp_path):
    """Each run starts (and stops) its own local Ray instance, with 1 and 4 CPUs."""
    from synthetic.generate import GenerateRequest, generate

    if ray.is_initialized():
        ray.shutdown()
    base = GenerateRequest(out=tmp_path / "local", frames=9, seed=11, size=(128, 96), workers=2, progress=False)
    generate(base)
    for name, workers in (("ray1", 1), ("ray4", 4)):
        generate(replace(base, out=tmp_path / name, backend="ray", workers=workers))
        assert not ray.is_initialized()                       # an instance started here is stopped
    files = sorted(p.relative_to(tmp_path / "local") for p in (tmp_path / "local").rglob("*") if p.is_file())
    assert len(files) > 9 * 3
    for name in ("ray1", "ray4"):
        other = sorted(p.relative_to(tmp_path / name) for p in (tmp_path / name).rglob("*") if p.is_file())
        assert other == files
        for f in files:
            assert (tmp_path / name / f).read_bytes() == (tmp_path / "local" / f).read_bytes(), f


def _dies_on_two_once(item: tuple[str, int]) -> int:
    """Item ``(marker, 2)`` kills its worker process the first time it runs (``marker`` remembers)."""
    marker, x = item
    m = Path(marker)
    if x == 2 and not m.exists():
        m.write_text("died once")
        os._exit(3)
    return x * 10


def _init_fails() -> None:
    raise RuntimeError("no weights here")


def test_local_workers_run_again_a_task_whose_worker_died(tmp_path):
    """A worker process that dies mid-task (a segfault, the OOM killer) is replaced and its task
    run again; with no retries left the run fails naming the task. (A multiprocessing.Pool
    waited for such a task for ever.)"""
    marker = str(tmp_path / "died")
    items = [(marker, x) for x in range(5)]
    got = dict(run_tasks(_dies_on_two_once, items, workers=2, max_retries=1))
    assert got == {x: 10 * x for x in range(5)} and Path(marker).read_text() == "died once"
    Path(marker).unlink()
    with pytest.raises(TaskFailed, match=r"task 2 failed: WorkerDied: .*exit code 3"):
        list(run_tasks(_dies_on_two_once, items, workers=2, max_retries=0))


def test_a_local_worker_whose_initializer_fails_fails_the_run_with_its_error():
    with pytest.raises(RuntimeError, match="no weights here"):
        list(run_tasks(_square, range(4), workers=2, initializer=_init_fails))


class _TwoArgError(Exception):
    """Pickles but does not unpickle (its ``__init__`` wants two arguments): a common kind."""

    def __init__(self, path: str, why: str) -> None:
        super().__init__(f"{path}: {why}")


def _raises_two_arg_error(x: int) -> int:
    if x == 1:
        raise _TwoArgError("frame_1.png", "unreadable")
    return x


def _init_raises_two_arg_error() -> None:
    raise _TwoArgError("weights.pt", "missing")


def _exits_on_two(x: int) -> int:
    if x == 2:
        sys.exit(0)
    return x


def _pid(_) -> tuple[int, str]:
    return os.getpid(), os.environ.get("OMP_NUM_THREADS", "")


def _dies_leaving_a_child(item: tuple[str, int]) -> int:
    """Its worker dies while a process it forked (its pid in ``pidfile``) still holds the
    worker's pipe and sentinel."""
    import time

    pidfile, x = item
    if x == 0:
        child = os.fork()
        if child == 0:
            time.sleep(60)
            os._exit(0)
        Path(pidfile).write_text(str(child))
        os._exit(3)
    return x


def test_a_task_error_that_does_not_unpickle_still_fails_the_run_naming_it_with_its_traceback():
    with pytest.raises(TaskFailed, match=r"task 1 failed: RuntimeError: _TwoArgError: frame_1.png: unreadable") as info:
        list(run_tasks(_raises_two_arg_error, range(3), workers=2))
    notes = "\n".join(getattr(info.value.cause, "__notes__", []))
    assert "in the worker process" in notes and "_raises_two_arg_error" in notes
    said = info.value.with_traceback_text()          # what the commands print: message, then where
    assert said.startswith("task 1 failed") and notes in said
    with pytest.raises(RuntimeError, match=r"_TwoArgError: weights.pt: missing"):
        list(run_tasks(_square, range(4), workers=2, initializer=_init_raises_two_arg_error))


def test_a_task_that_exits_fails_the_run_at_once_instead_of_being_run_again():
    with pytest.raises(TaskFailed, match=r"task 2 failed: SystemExit"):
        list(run_tasks(_exits_on_two, range(4), workers=2))


def _init_exits() -> None:
    sys.exit(0)


def _refuse_to_unpickle():
    raise TypeError("this result's class is not known here")


class _UnreadableHere:
    """Pickles in the worker; its unpickling (in the parent) raises."""

    def __reduce__(self):
        return _refuse_to_unpickle, ()


def _unreadable_on_one(x: int):
    return _UnreadableHere() if x == 1 else x


def test_an_initializer_that_exits_or_a_result_that_does_not_unpickle_fail_the_run_naming_it():
    # an initializer's SystemExit(0) re-raised here would end the command with exit code 0
    with pytest.raises(RuntimeError, match=r"initializer raised SystemExit") as info:
        list(run_tasks(_square, range(4), workers=2, initializer=_init_exits))
    assert not isinstance(info.value, SystemExit)
    with pytest.raises(TaskFailed, match=r"task 1 failed: RuntimeError: what its worker sent back could not be "
                                         r"read: TypeError: this result's class is not known here"):
        list(run_tasks(_unreadable_on_one, range(3), workers=2))


def test_a_single_item_still_runs_in_a_worker_with_a_workers_threads():
    """A resumed sweep's last trial runs as its siblings did (its numbers depend on threads)."""
    (i, (pid, omp)), = run_tasks(_pid, [0], workers=2)
    assert i == 0 and pid != os.getpid() and omp == str(max(1, (os.cpu_count() or 1) // 2))


def test_a_dead_worker_is_noticed_while_a_process_it_forked_holds_its_pipe(tmp_path):
    import signal
    import time

    pidfile = tmp_path / "child.pid"
    start = time.monotonic()
    try:
        with pytest.raises(TaskFailed, match=r"task 0 failed: WorkerDied: .*exit code 3"):
            list(run_tasks(_dies_leaving_a_child, [(str(pidfile), x) for x in range(3)], workers=2, max_retries=0))
        assert time.monotonic() - start < 40      # not when the child ends, 60 s on
    finally:
        if pidfile.exists():
            try:
                os.kill(int(pidfile.read_text()), signal.SIGKILL)
            except ProcessLookupError:
                pass
