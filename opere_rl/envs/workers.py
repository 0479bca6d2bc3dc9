"""The process pools of the simulator's parallel work (episodes, ground-truth rollouts).

:func:`map_tasks` runs ``worker_type(*args).run(task)`` for every task, here
or in a pool where each worker process builds one ``worker_type(*args)`` (its
own copy of the env and policy) and runs torch on one thread. Workers start
by "forkserver" where available, else "spawn" (torch and fork can deadlock).
As with any start method but fork, a script that uses more than one process
must do so under ``if __name__ == "__main__":``. The first pool of a process
starts the forkserver, which imports the simulator once (a few seconds);
later pools fork from it in milliseconds.
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Iterable, Iterator
from typing import Any, Protocol

#: Modules the forkserver imports before it forks workers.
PRELOAD = ["opere_rl.envs.ground_truth", "opere_rl.envs.simulate"]


class Worker(Protocol):
    def run(self, task: Any) -> Any: ...


_WORKER: Worker | None = None  # a worker process's own worker


def map_tasks(
    worker_type: type[Worker], args: tuple, tasks: Iterable[Any], processes: int, *, ordered: bool
) -> Iterator[Any]:
    """``worker_type(*args).run(task)`` for each task: in this process (``processes`` 1) or over a pool,
    in task order (``ordered``) or as they finish. ``worker_type`` must be a module-level class."""
    if processes == 1:
        yield from map(worker_type(*args).run, tasks)
        return
    with pool_context().Pool(processes, initializer=_init_worker, initargs=(worker_type, args)) as pool:
        yield from (pool.imap if ordered else pool.imap_unordered)(_run_task, tasks)


def pool_context() -> multiprocessing.context.BaseContext:
    """"forkserver" with :data:`PRELOAD` imported (workers start without re-importing torch), else "spawn"."""
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(PRELOAD)  # takes effect when the server first starts
    return context


def _init_worker(worker_type: type[Worker], args: tuple) -> None:
    import torch

    torch.set_num_threads(1)  # the workers already fill the cores
    global _WORKER
    _WORKER = worker_type(*args)


def _run_task(task: Any) -> Any:
    return _WORKER.run(task)
