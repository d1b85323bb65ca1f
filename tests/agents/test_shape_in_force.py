"""SL-DMPC follows the shape in force of ``formation.transform`` (issue 26 part 4)."""

from __future__ import annotations

import numpy as np

import formation_env
from formation_env import make_scenario, registry

FILE = {"shape": "single_file", "from_s": 10.0, "to_s": 15.0, "blend": 4.0, "lateral": 0.5}


def test_sldmpc_reads_the_slots_in_force():
    scn = make_scenario(6, reference={"kind": "line", "start": [0.0, 0.0, 0.0], "speed": 1.0}, duration=30.0,
                        transform=[FILE])
    env = formation_env.FormationEnv(scn)
    ctrl = registry.build("sldmpc", env, None).controller
    obs, _ = env.reset(seed=0)
    ctrl.reset(0)
    for k in range(260):
        u = ctrl.act(obs)
        assert np.array_equal(ctrl.learner._offsets, env.model.offsets_at(k))
        obs = env.step(u)[0]
