"""Steady formation error on an arc (issue 11): every controller, 16 robots, no obstacles, slot vs leader targets.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/arc_steady.py [--controllers sldmpc,dmpc,cbf,lqr]
        [--robots 16] [--yaw-rate 0.1] [--duration 40] [--seeds 0] [--modes slot,leader]

Steady eps_p is the largest RMS slot error eps_p(t) = sqrt(mean_i ||delta_i(t)||^2) (the metric of
``final_formation_error_m``) over the last quarter of the episode, after the start transient; the worst single
robot's ||delta_i|| over that window is shown beside it. Target (issue 11): eps_p <= 0.05 m under the slot reference.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from formation_env import FormationModel, make_scenario  # noqa: E402
from formation_env.metrics import slot_error_vectors  # noqa: E402
from formation_env.runner import run_episode  # noqa: E402


def arc_scenario(m: int, yaw: float, duration: float, mode: str):
    return make_scenario(m, name=f"arc_{m}_{mode}", duration=duration,
                         reference={"kind": "arc", "start": (0.0, 0.0, 0.0), "speed": 1.0, "yaw_rate": yaw},
                         formation_reference=mode)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controllers", default="sldmpc,dmpc,cbf,lqr")
    ap.add_argument("--robots", type=int, default=16)
    ap.add_argument("--yaw-rate", type=float, default=0.1)
    ap.add_argument("--duration", type=float, default=40.0)
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--modes", default="slot,leader")
    a = ap.parse_args()
    try:
        import torch
        torch.set_num_threads(1)
    except ImportError:
        pass
    print(f"arc: M = {a.robots}, v_r = 1 m/s, omega_r = {a.yaw_rate} rad/s, {a.duration} s, no obstacles")
    print("| controller | reference | seed | steady eps_p [m] | worst robot [m] | final eps_p [m] | collisions |")
    print("|---|---|---|---|---|---|---|")
    for mode in a.modes.split(","):
        scn = arc_scenario(a.robots, a.yaw_rate, a.duration, mode)
        model = FormationModel.from_scenario(scn)
        for name in a.controllers.split(","):
            for seed in (int(s) for s in a.seeds.split(",")):
                ep = run_episode(scn, name, {}, seed=seed, random_start=True)
                delta = np.linalg.norm(slot_error_vectors(ep.trajectory, model), axis=-1)   # (K + 1, M)
                rms = np.sqrt(np.mean(delta ** 2, axis=1))
                tail = slice(int(0.75 * len(rms)), None)
                print(f"| {name} | {mode} | {seed} | {rms[tail].max():.4f} | {delta[tail].max():.4f} | "
                      f"{rms[-1]:.4f} | {ep.metrics['collisions']} |", flush=True)


if __name__ == "__main__":
    main()
