"""dqpipe.workers: jobs in this process or in worker processes, the same results, and a Ctrl-C held while a job is
handed to a pool."""

import contextlib
import os
import signal

import pytest

from dqpipe.workers import _ctrl_c_held, job_executor, worker_count


def square(value: int) -> int:
    return value * value


@pytest.mark.parametrize("workers", [1, 2])
def test_jobs_give_the_same_results_in_this_process_and_in_workers(workers):
    with job_executor(square, workers) as submit:
        futures = [submit(value) for value in range(5)]
        assert [future.result() for future in futures] == [0, 1, 4, 9, 16]


def test_worker_count_is_at_least_one_and_at_most_the_jobs():
    assert worker_count(3, 2) == 2 and worker_count(1, 0) == 1 and worker_count(0, 1000) >= 1


def test_a_ctrl_c_held_while_a_job_is_handed_over_reaches_the_handler_sigint_had():
    """Regression: a held Ctrl-C was always raised as KeyboardInterrupt, so one that landed while a training run's
    validation handed its episodes to the workers stopped the run at once, without the checkpoint its own handler
    (stop at the episode's end, after a checkpoint) would have made."""
    calls = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: calls.append(signum))
    try:
        with _ctrl_c_held():
            os.kill(os.getpid(), signal.SIGINT)
            assert calls == []  # held inside the block
        assert calls == [signal.SIGINT]
        signal.signal(signal.SIGINT, signal.default_int_handler)
        with pytest.raises(KeyboardInterrupt), _ctrl_c_held():
            os.kill(os.getpid(), signal.SIGINT)
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        with _ctrl_c_held():
            os.kill(os.getpid(), signal.SIGINT)  # ignored before: ignored after
    finally:
        signal.signal(signal.SIGINT, previous)


def test_the_workers_end_when_the_process_that_started_them_is_killed(tmp_path):
    """Regression: a stage killed outright (SIGTERM to the evaluate stage, as ``scripts/grid-stop`` sends; SIGKILL;
    the OOM killer) left its workers and their fork server alive for good: each worker holds both ends of its job
    queue, so it never reads an end of file. They kept ~0.5 GB each and the stage's stdout, so whatever read that
    (a test, ``dvc``, a pipe) waited for ever."""
    import subprocess
    import sys
    import time

    pids_file = tmp_path / "worker_pids"
    script = tmp_path / "stage.py"
    script.write_text(f"""
import os, time
from dqpipe.workers import job_executor
def pid(_):
    return os.getpid()
if __name__ == "__main__":
    with job_executor(pid, 2) as submit:
        futures = [submit(i) for i in range(8)]
        open({str(pids_file)!r}, "w").write(" ".join(str(p) for p in sorted({{f.result() for f in futures}})))
        time.sleep(60)
""")
    stage = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 120
        while not (pids_file.exists() and pids_file.read_text()) and time.monotonic() < deadline:
            assert stage.poll() is None, stage.stdout.read().decode()
            time.sleep(0.2)
        workers = [int(pid) for pid in pids_file.read_text().split()]
        assert workers
        stage.kill()
        stage.wait()
        deadline = time.monotonic() + 30
        while any(os.path.exists(f"/proc/{pid}") for pid in workers) and time.monotonic() < deadline:
            time.sleep(0.2)
        alive = [pid for pid in workers if os.path.exists(f"/proc/{pid}")]
        assert not alive, f"workers {alive} outlived the process that started them"
        stage.stdout.read()  # every holder of the stage's stdout has ended: no wait for ever
    finally:
        stage.kill()
        for pid in [int(p) for p in pids_file.read_text().split()] if pids_file.exists() else []:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


def test_the_fork_server_ends_with_its_owner_even_while_it_imports_its_preload(tmp_path):
    """Regression: the fork server noticed its owner's end only once its preload (seconds: torch) was imported, so a
    stage stopped during its setup left the server importing, holding the stage's stdout, after the stage had
    ended (a CI run's Ctrl-C test found it alive)."""
    import subprocess
    import sys

    from processes import wait_until_group_ends

    (tmp_path / "slow_preload.py").write_text("import time\ntime.sleep(60)\n")
    # On PYTHONPATH: the server imports its preload from the path it starts with, not from its owner's sys.path.
    path = os.pathsep.join(filter(None, [str(tmp_path), os.environ.get("PYTHONPATH")]))
    owner = subprocess.Popen(
        [sys.executable, "-c", "from dqpipe.workers import start_fork_server\nstart_fork_server(['slow_preload'])\n"
         "print('started')"],
        stdout=subprocess.PIPE, text=True, start_new_session=True, env={**os.environ, "PYTHONPATH": path})
    try:
        assert owner.stdout.readline().strip() == "started"
        owner.wait(timeout=30)
        assert wait_until_group_ends(owner.pid, timeout_s=10) == []  # the server, not the 60 s import, decides
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(owner.pid, signal.SIGKILL)
