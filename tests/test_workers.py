"""dqpipe.workers: jobs in this process or in worker processes, the same results, and a Ctrl-C held while a job is
handed to a pool."""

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
