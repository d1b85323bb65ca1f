"""Record the per-step outputs of the SL-DMPC learner on fixed states, for the kernel regression tests.

``tests/agents/test_kernel_reference.py`` replays every recorded step context on the current code and compares
the predicted rollouts (poses, errors, inputs, barrier values and gradients, relative features, costs, margins),
the adjoint gradients (open and closed loop), the applied input and one paper-learner sweep with what this
script stored. The stored file was written by the numpy implementation that preceded the compiled kernels
(commit b6f3ee2); rerunning this script overwrites it with what the current code computes.

    python tests/agents/data/record_kernel_reference.py        # -> tests/agents/data/kernel_reference.npz
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

import formation_env
from formation_env.evaluation import rollout
from sldmpc_agents.controller import SLDMPC, SLDMPCConfig
from sldmpc_agents.learner import StepContext

HERE = Path(__file__).parent
OUT = HERE / "kernel_reference.npz"


def cases():
    """(case name, scenario builder spec, config overrides, mode, steps at which to record)."""
    return [
        ("paper_sim", {"preset": "paper_sim"}, {}, "online", [0, 150, 165, 180, 650, 668]),
        ("paper_sim_shielded", {"preset": "paper_sim"}, {}, "shielded", [0, 20, 160, 175]),
        ("arc5", {"toml": "benchmarks/scenarios/arc5.toml"}, {}, "online", [0, 60, 230]),
        ("knn64", {"make": dict(num_robots=64, columns=8, graph="knn", obstacles=[[4.0, 1.0, 0.3], [6.0, -3.0, 0.4]],
                                duration=8.0)}, {}, "online", [0, 40]),
        ("semi_implicit", {"make": dict(num_robots=6, obstacles=[[2.0, 2.0, 0.25]], integrator="semi_implicit",
                                        limits={"speed_min": 0.0, "speed_max": 2.0}, duration=10.0)},
         {}, "online", [0, 60]),
        ("paper_learner", {"preset": "paper_sim"}, {"learner": "paper"}, "online", [0, 160]),
    ]


def build(spec: dict):
    if "preset" in spec:
        return formation_env.load_scenario(spec["preset"])
    if "toml" in spec:
        return formation_env.load_scenario(str(Path(__file__).parents[3] / spec["toml"]))
    return formation_env.make_scenario(**spec["make"])


def _ctx_arrays(ctx: StepContext, prefix: str, out: dict) -> None:
    out[prefix + "k"] = np.array(ctx.k)
    for name in ("pose", "error", "leader_pos", "plan", "targets", "feedforward", "slot_shift"):
        val = getattr(ctx, name)
        if val is not None:
            out[prefix + name] = np.array(val)


def _weights(w, prefix: str, out: dict) -> None:
    for name in ("actor", "gain", "omega0", "omega1", "barrier_weight", "obstacle"):
        out[prefix + "w_" + name] = getattr(w, name).copy()


def _rollout_arrays(ro, prefix: str, out: dict) -> None:
    out[prefix + "cost"] = ro.cost.copy()
    out[prefix + "margins"] = ro.margins.copy()
    for name in ("q", "x", "u", "pre", "sig"):
        out[prefix + name] = np.array(getattr(ro, name))
    for field in ("value", "grad_x", "min_s", "features"):
        out[prefix + "bar_" + field] = np.array([getattr(b, field) for b in ro.bars])
    # the optional outputs: stored as zeros where the numpy code returned None (no active term)
    m = ro.cost.shape[0]
    out[prefix + "bar_grad_pos"] = np.array([np.zeros((m, 2)) if b.grad_pos is None else b.grad_pos for b in ro.bars])
    out[prefix + "bar_grad_theta"] = np.array([np.zeros(m) if b.grad_theta is None else b.grad_theta for b in ro.bars])
    out[prefix + "bar_grad_speed"] = np.array([np.zeros(m) if b.grad_speed is None else b.grad_speed for b in ro.bars])


def record() -> dict:
    out: dict = {}
    index = []
    for name, spec, overrides, mode, steps in cases():
        scn = build(spec)
        env = formation_env.parallel_env(scn)
        cfg = SLDMPCConfig(**overrides)
        ctrl = SLDMPC.from_env(env, cfg, mode=mode, seed=0)
        ln = ctrl.learner
        wanted = set(steps)
        hook_name = "shield_step" if mode == "shielded" else "learn_step"
        original = getattr(ln, hook_name)

        def hook(ctx, _name=name, _ln=ln, _ctrl=ctrl, _original=original):
            if ctx.k in wanted:
                prefix = f"{_name}/{ctx.k}/"
                _ctx_arrays(ctx, prefix, out)
                _weights(_ln.w, prefix, out)
                out[prefix + "partner_index"] = _ctrl.network.partner_index.copy()
                if _ln.cfg.learner == "paper":
                    if _ln._terminal is not None:       # x^prev(k+N) of the previous sweep (eq. 17's second term)
                        for t_name, t_val in zip(("x", "z", "b"), _ln._terminal):
                            out[prefix + "terminal_" + t_name] = np.array(t_val)
                    w0 = _ln.w.copy()
                    t0 = _ln._terminal
                    j = _ln.sweep(ctx)
                    out[prefix + "sweep_j"] = j
                    _weights(_ln.w, prefix + "sweep_", out)
                    _ln.w = w0
                    _ln._terminal = t0
                else:
                    ro = _ln.rollout(ctx, record=True)
                    _rollout_arrays(ro, prefix + "ro_", out)
                    out[prefix + "grad_open"] = _ln.gradient(ctx, ro)
                    out[prefix + "grad_closed"] = _ln.gradient(ctx, ro, closed_loop=True)
                index.append({"case": _name, "k": int(ctx.k)})
            return _original(ctx)

        setattr(ln, hook_name, hook)
        traj = rollout(env, ctrl, seed=0, max_steps=max(steps) + 1)
        out[f"{name}/actions"] = np.array(traj.actions)[: max(steps) + 1]
        print(name, "recorded", sorted(wanted))
    out["index"] = np.array(json.dumps({"cases": [dict(name=c[0], spec=c[1], config=c[2], mode=c[3], steps=c[4])
                                                  for c in cases()], "records": index}))
    return out


if __name__ == "__main__":
    data = record()
    np.savez_compressed(OUT, **data)
    print("wrote", OUT, sum(v.nbytes for v in data.values()) // 1024, "KiB")
