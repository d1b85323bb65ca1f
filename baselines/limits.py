"""The upper bound of every count a user gives the ``sldmpc`` command line, in one place.

Each bound is checked while the arguments are parsed, before any file is written or any work starts, so no
argument value can start a run that cannot finish or that grows past the memory budget (about 2 GB; measured
in ``tests/baselines/test_cli_limits.py``). ``sldmpc <command> --help`` shows each flag's range and
``docs/errors.md`` lists them all.

The budget of a count is what it costs to hold, not how long it takes: a comparison keeps one metrics record
per run (a few kB) and rewrites ``results.csv`` as runs finish, so the runs of one comparison or sweep are
bounded by :data:`MAX_RUNS`; a training run holds nothing per episode beyond a number, so the training
bounds only keep a typo (an extra ``000``) from starting a job of years.
"""

from __future__ import annotations

import os

__all__ = ["MAX_EPISODES", "MAX_GAIN_SEARCH", "MAX_KAPPA", "MAX_RECORDED_ROBOT_STEPS", "MAX_REPRODUCE_SEEDS",
           "MAX_RUNS", "MAX_SEED",
           "MAX_SEEDS", "MAX_STEPS", "MAX_TIMESTEPS", "MAX_VALIDATION_EPISODES", "MAX_WORKERS", "max_workers"]

MAX_SEED = 2**32 - 1
"""Largest seed value (``--seed``, each seed of ``--seeds``): numpy's legacy seed range."""
MAX_SEEDS = 10_000
"""Most seeds one ``--seeds`` list may give (``compare``, ``sweep``), counted before any list is built."""
MAX_RUNS = 20_000
"""Most runs of one ``compare`` (controllers x starts) or ``sweep`` (controllers x scenarios)."""
MAX_STEPS = 1_000_000
"""Largest ``--steps``: the longest episode a scenario may have (``formation_env.scenario.MAX_STEPS``, the same
number; tests/baselines/test_limits.py checks they agree)."""
MAX_EPISODES = 10_000
"""Largest ``train --episodes`` and ``reproduce --episodes``."""
MAX_VALIDATION_EPISODES = 1_000
"""Largest ``train --validation-episodes``."""
MAX_GAIN_SEARCH = 30
"""Largest ``train --gain-search`` (30 halvings scale the barrier gain by 1e-9)."""
MAX_TIMESTEPS = 1_000_000_000
"""Largest PPO budget (``train-ppo --timesteps``, ``compare --ppo-timesteps``) [robot-steps]."""
MAX_REPRODUCE_SEEDS = 1_000
"""Largest ``reproduce --seeds``, ``--ablation-seeds`` and ``--deploy-seeds``."""
MAX_KAPPA = 1e6
"""Largest penalty weight ``--kappa``."""
MAX_RECORDED_ROBOT_STEPS = 3_000_000
"""Most robot-steps M x (K + 1) the episodes running at once may record (``run``; ``compare`` and ``sweep``:
times ``--workers``). A trajectory holds about 400 B a robot-step while it is scored (measured: 1,000 robots x
1,000 steps grew the process by 365 MB), so this keeps one episode near 1.2 GB; a longer episode of a large
team is refused with the ``--steps`` that fits."""
MAX_WORKERS = 64
"""Largest ``--workers`` on any machine; see :func:`max_workers`."""


def max_workers() -> int:
    """The ``--workers`` bound of this machine: its CPU count, at least 4 and at most :data:`MAX_WORKERS`.

    Each worker is a process that imports the whole stack (about 150-400 MB), so more workers than cores only
    adds memory and slows every run.
    """
    return max(4, min(MAX_WORKERS, os.cpu_count() or 1))
