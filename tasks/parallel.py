"""Several simulated tasks in worker processes: torchrl's ``ParallelEnv`` with a parent that sleeps.

torchrl 0.14's ``ParallelEnv._wait_for_workers`` spin-polls shared-memory "done" flags: while the
workers simulate and render, the parent keeps a core at 100 %. On a 2-core machine two workers plus
a spinning parent need three cores (measured: the parent spent 7.5 ms of CPU per 2-worker step and
2 workers ran no faster than 1). :class:`TaskParallelEnv` polls the same flags for a short spin
(cheap when the workers are nearly done) and then sleeps between polls, so the workers get the
cores. Everything else is torchrl's: same specs, same shared buffers, same commands, same
timeout and dead-worker checks. Where the private fields it reads are missing (another torchrl
version, ``use_buffers=False``), it uses torchrl's own wait.

Example:
    >>> from tasks import make_parallel_env
    >>> env = make_parallel_env("reach_block", 2, seed=0)    # doctest: +SKIP
    >>> env.rollout(10).batch_size                           # doctest: +SKIP
    torch.Size([2, 10])
"""

from __future__ import annotations

import contextlib
import functools
import time

from torchrl.envs import ParallelEnv

__all__ = ["TaskParallelEnv", "make_parallel_env"]


class TaskParallelEnv(ParallelEnv):
    """``torchrl.envs.ParallelEnv`` whose parent sleeps while its workers step.

    Class attributes (tunable per instance):
        spin_polls: flag polls before the parent starts sleeping (~0.1 ms of spinning).
        sleep_s: sleep between polls after that (the added latency per step is at most this plus
            the OS wake-up time, against 2-7 ms for one simulated 224² step).
        health_every: polls between timeout / dead-worker checks.
    """

    spin_polls = 200
    sleep_s = 5e-5
    health_every = 256

    def _wait_for_workers(self, workers_range):
        flags = getattr(self, "_shm_done_flags", None)
        index = getattr(self, "_worker_indices", None)
        if not getattr(self, "_use_buffers", False) or flags is None or index is None:
            return super()._wait_for_workers(workers_range)
        workers = [index[i] for i in workers_range]
        timeout = self.BATCHED_PIPE_TIMEOUT
        t0 = time.monotonic()
        polls = 0
        while True:
            if all(flags[w] for w in workers):
                for w in workers:
                    flags[w] = 0
                return
            polls += 1
            if polls > self.spin_polls:
                time.sleep(self.sleep_s)
            if polls % self.health_every == 0:
                self._check_workers(workers_range, flags, index, t0, timeout)

    # torchrl checks for dead workers before each reset / step and then stops the live ones with
    # terminate(), sleep(0.1 s) and close(); a worker slower than that to exit (a loaded machine)
    # makes close() raise "Cannot close a process while it is still running" instead of naming the
    # dead worker. Finish the shutdown and raise what happened.
    def _step(self, tensordict):
        try:
            return super()._step(tensordict)
        except ValueError as err:
            self._raise_dead_worker(err)

    def _reset(self, tensordict=None, **kwargs):
        try:
            return super()._reset(tensordict, **kwargs)
        except ValueError as err:
            self._raise_dead_worker(err)

    def _raise_dead_worker(self, err: ValueError):
        if "still running" not in str(err):
            raise err
        codes = {}
        for i, w in enumerate(self._workers):
            with contextlib.suppress(ValueError):  # closed by torchrl already: nothing left to stop or read
                w.join(2)
                if w.is_alive():
                    w.kill()
                    w.join(5)
                codes[i] = w.exitcode
        raise RuntimeError(f"a ParallelEnv worker died; all workers are stopped now (exit codes by worker "
                           f"{codes})") from err

    def _check_workers(self, workers_range, flags, index, t0, timeout) -> None:
        if time.monotonic() - t0 > timeout:
            raise RuntimeError(f"Failed to run all workers within the {timeout} sec time limit. This threshold "
                               "can be increased via the BATCHED_PIPE_TIMEOUT env variable.")
        for i in workers_range:
            if not flags[index[i]] and not self._workers[i].is_alive():
                try:
                    self._shutdown_workers()
                finally:
                    raise RuntimeError(f"Cannot proceed, worker {i} dead.")


def make_parallel_env(name: str, num_workers: int = 2, *, seed: int | None = None, **make_env_kwargs) -> TaskParallelEnv:
    """``num_workers`` copies of a task, each in its own spawned process (batch size ``[num_workers]``).

    Args:
        name: task name from :func:`tasks.list_tasks`.
        num_workers: worker processes.
        seed: seeds the workers through torchrl's ``set_seed`` (worker 0 ``seed``, each next one
            torchrl's ``seed_generator`` of the previous), so their random resets differ.
        **make_env_kwargs: passed to :func:`tasks.make_env` in every worker (``cameras``,
            ``image_size``, ``max_steps``, ``robot``, ...).
    """
    import tasks

    tasks.task_class(name)  # an unknown name fails here, before any worker is spawned
    env = TaskParallelEnv(int(num_workers), functools.partial(tasks.make_env, name, **make_env_kwargs))
    if seed is not None:
        env.set_seed(seed)
    return env
