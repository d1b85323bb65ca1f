"""The distilled policy on ``sldmpc reproduce``'s unseen deployment layouts, beside DMPC's recorded runs.

    python benchmarks/distilled_targets.py POLICY.npz --scenario paper_sim --reference runs/reproduce/results.json
    python benchmarks/distilled_targets.py --controller sldmpc --scenario paper_real --reference runs/reproduce/results.json

Deploys the policy frozen (no learning, no guard) on the 10 random starts with the obstacle layouts of
:func:`sldmpc_agents.experiments._unseen_obstacles` (generator seed 2024, as ``reproduce``), and prints per
layout and in the mean: collisions, constraint violations, final ε_p and J_cl, with DMPC's J_cl on the same
layouts read from a ``reproduce`` results.json (``offline_sim`` for paper_sim, ``S2`` for paper_real): DMPC is
slow, so it is run once by ``reproduce`` and reused here.

``--controller sldmpc`` runs the online learner instead (learning at every step, behind its guard, exactly as
``reproduce``'s S1 runs it), and ``--controller sldmpc-u0`` its initial policy behind the same guard: the expert
the distilled policy imitates, on the same layouts and starts.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

import formation_env
from sldmpc_agents.experiments import DMPC_REFERENCE, _unseen_obstacles, run_episode


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("policy", nargs="?", default=None, help="a policy file (deployed frozen; --controller policy)")
    ap.add_argument("--controller", default="policy", choices=("policy", "sldmpc", "sldmpc-u0"),
                    help="policy: the file frozen; sldmpc: online SL-DMPC with its guard; sldmpc-u0: u⁰ with it")
    ap.add_argument("--scenario", default="paper_sim", choices=("paper_sim", "paper_real"))
    ap.add_argument("--reference", default=None, help="a `sldmpc reproduce` results.json with DMPC's runs")
    ap.add_argument("--layouts", type=int, default=10)
    ap.add_argument("--layout-seed", type=int, default=2024,
                    help="generator seed of the layouts (2024: reproduce's; another to compare policies on layouts "
                         "no target is read on)")
    ap.add_argument("--first-seed", type=int, default=0, help="reset seed of the first random start")
    args = ap.parse_args(argv)
    if (args.controller == "policy") != (args.policy is not None):
        ap.error("give a policy file with --controller policy (the default) and none with sldmpc / sldmpc-u0")
    layouts = _unseen_obstacles(formation_env.parallel_env(args.scenario).model, np.random.default_rng(args.layout_seed),
                                args.layouts)
    dmpc = None
    if args.reference:
        res = json.loads(open(args.reference).read())
        dmpc = [r["closed_loop_cost"] for r in res["offline_sim" if args.scenario == "paper_sim" else "S2"]
                [DMPC_REFERENCE]]
    rows = []
    print("| layout | collisions | violations | final ε_p [m] | J_cl | J_cl DMPC | ratio |")
    print("|---|---|---|---|---|---|---|")
    for s, obst in enumerate(layouts):
        if args.controller == "policy":
            met = run_episode(args.scenario, args.first_seed + s, {}, "offline", args.policy, {"obstacles": obst})
        else:
            met = run_episode(args.scenario, args.first_seed + s, {}, "online", None, {"obstacles": obst},
                              args.controller)
        j = met["closed_loop_cost"]
        jd = dmpc[s] if dmpc else float("nan")
        rows.append((met["collisions"], met["constraint_violations"], met["final_formation_error_m"], j, jd))
        print(f"| {s} | {rows[-1][0]} | {rows[-1][1]} | {rows[-1][2]:.3f} | {j:.1f} | {jd:.1f} | {j / jd:.3f} |",
              flush=True)
    a = np.array(rows, dtype=float)
    print(f"| all | {int(a[:, 0].sum())} | {int(a[:, 1].sum())} | worst {a[:, 2].max():.3f} | mean {a[:, 3].mean():.1f} | "
          f"mean {a[:, 4].mean():.1f} | {a[:, 3].mean() / a[:, 4].mean():.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
