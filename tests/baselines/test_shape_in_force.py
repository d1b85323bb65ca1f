"""The baselines follow the shape in force of ``formation.transform`` (issue 26 part 4): robots exactly on their
transformed slots, moving with the leader, are left alone; the same poses against the rigid shape are not."""

from __future__ import annotations

import numpy as np
import pytest

import formation_env
from formation_env import make_scenario, registry

LINE = {"kind": "line", "start": [0.0, 0.0, 0.0], "speed": 1.0}
FILE = {"shape": "single_file", "from_s": 0.0, "to_s": 50.0, "blend": 4.0, "lateral": 0.5}   # in force at once


def _on_the_file(transform: bool):
    base = make_scenario(4, reference=LINE, duration=10.0, transform=[FILE])
    mdl = formation_env.FormationEnv(base).model
    q_r = mdl.reference(0)
    poses = [[x, y, q_r[2], q_r[3]] for x, y in q_r[:2] + mdl.offsets_at(0)]
    scn = base.replace(initial={"kind": "fixed", "poses": poses})
    return scn if transform else scn.replace(formation={"transform": []})


@pytest.mark.parametrize("name", ["lqr", "cbf", "dmpc"])
def test_a_baseline_holds_robots_on_their_transformed_slots(name):
    inputs = {}
    for transform in (True, False):
        env = formation_env.FormationEnv(_on_the_file(transform))
        ctrl = registry.build(name, env, None).controller
        obs, _ = env.reset(seed=0)
        ctrl.reset(0)
        u = np.stack([ctrl.act(obs)[a] for a in env.agents])
        inputs[transform] = np.abs(u).max()
    assert inputs[True] < 1e-2
    assert inputs[False] > 0.3
