"""Hypothesis profiles of the fuzz suite.

``ci`` (the default) is derandomised (a fixed seed derived from each test), keeps no example database, bounds
the examples per test and gives each example a deadline, so the whole suite is reproducible. The suite (files,
scenarios, env, the command line, make_scenario, the RL APIs, interrupted runs; 19 tests) takes about 32 s of
CPU (measured: 32.3 s user, 69 s wall on 2 cores shared with a load average of 8). ``HYPOTHESIS_PROFILE=deep``
runs many more random examples for a longer local search.
"""

from __future__ import annotations

import os
import resource

import pytest
from hypothesis import HealthCheck, settings

settings.register_profile("ci", derandomize=True, database=None, max_examples=300, deadline=2000,
                          print_blob=True, suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("deep", max_examples=2000, deadline=5000, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

MEMORY_BUDGET_MB = 500
"""Largest growth of the process's peak RSS allowed over one fuzz test (all its examples)."""


@pytest.fixture(autouse=True)
def memory_budget():
    """Fail a fuzz test whose examples raised the process's peak memory by more than MEMORY_BUDGET_MB."""
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024          # KiB -> MiB (Linux)
    yield
    grown = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 - before
    assert grown < MEMORY_BUDGET_MB, f"peak RSS grew by {grown:.0f} MiB (budget {MEMORY_BUDGET_MB} MiB)"
