"""The process pools of the simulator's parallel work (episodes, ground-truth rollouts).

Workers start by "forkserver" where available, else "spawn" (torch and fork
can deadlock). As with any start method but fork, a script that uses more
than one process must do so under ``if __name__ == "__main__":``. The first
pool of a process starts the forkserver, which imports the simulator once (a
few seconds); later pools fork from it in milliseconds.
"""

from __future__ import annotations

import multiprocessing

#: Modules the forkserver imports before it forks workers.
PRELOAD = ["opere_rl.envs.ground_truth", "opere_rl.envs.simulate"]


def pool_context() -> multiprocessing.context.BaseContext:
    """"forkserver" with :data:`PRELOAD` imported (workers start without re-importing torch), else "spawn"."""
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(PRELOAD)  # takes effect when the server first starts
    return context


def init_torch_worker() -> None:
    """One torch thread per worker: the workers already fill the cores."""
    import torch

    torch.set_num_threads(1)
