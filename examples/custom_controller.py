"""Write a controller, register it through the ``safe_formation.controllers`` entry points, and run it.

    python examples/custom_controller.py              # whole paper_sim episodes
    python examples/custom_controller.py --fast       # 40 steps (what the tests run)

The controller, ``soft-lqr``, applies a fraction of each robot's local LQR gain to its formation error,
``u_i = sat(gain · K_i e_i)``: it is built from the published model ``env.model`` and reads only each robot's
own observation, as every controller must. A package makes it available to every command by declaring its
:class:`ControllerSpec` as an entry point in its ``pyproject.toml`` and being installed::

    [project.entry-points."safe_formation.controllers"]
    soft-lqr = "my_package.plugin:SOFT_LQR"

This script shows both ways in:

1. in this process, ``registry.register_controller(SOFT_LQR)`` and ``run_episode`` (tests, notebooks);
2. as an installed plug-in: it writes the metadata pip would install (a ``.dist-info`` folder with that
   ``entry_points.txt``) into a temporary folder and runs ``sldmpc run --controller soft-lqr`` in a process
   whose path has that folder, so the command finds the controller through the entry point group exactly as it
   would after ``pip install my_package``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")

import numpy as np  # noqa: E402

from formation_env import registry  # noqa: E402
from formation_env.evaluation import observation_array  # noqa: E402
from formation_env.runner import run_episode  # noqa: E402


class SoftLQR:
    """``u_i = sat(gain · K_i e_i)`` (plus the slot's own input on curved references); no obstacle avoidance.

    Args:
        model: the scenario's published ``FormationModel`` (``env.model``).
        gain: the fraction of the LQR gain applied, in (0, 1].
    """

    name = "soft-lqr"

    def __init__(self, model, gain: float) -> None:
        if not 0.0 < gain <= 1.0:
            raise registry.ControllerError(f"controller 'soft-lqr': gain must be in (0, 1], got {gain}")
        self.model = model
        self.gains = gain * model.lqr()[1]            # (M, 2, 4): K_i of every robot
        self.agents = list(model.agents)

    def reset(self, seed: int | None = None) -> None:
        """Nothing to reset: the controller has no state."""

    def act(self, observations: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Per-agent observations -> per-agent inputs ``[a, ω]``."""
        obs = self.model.observation.unpack(observation_array(observations, self.model))
        u = np.einsum("mij,mj->mi", self.gains, obs.error)
        if self.model.reference_mode == "slot":
            u += obs.reference[:, 5:3:-1]             # the slot's own input (a*_i, ω*_i) as feedforward
        return dict(zip(self.agents, self.model.saturate(u)))


SOFT_LQR = registry.ControllerSpec(
    name="soft-lqr",
    factory=lambda env, options: SoftLQR(env.model, float(options.get("gain", 0.5))),
    help="a fraction of the local LQR gain (an example)",
    options={"gain": "fraction of the LQR gain, in (0, 1] (default 0.5)"},
)


def run_as_plugin(scenario: str, steps: int | None) -> str:
    """Run ``sldmpc run --controller soft-lqr`` with this module installed as a plug-in (see the docstring).

    Returns:
        The command's standard output.
    """
    with tempfile.TemporaryDirectory() as tmp:
        info = Path(tmp) / "soft_lqr_example-0.1.dist-info"
        info.mkdir()
        (info / "METADATA").write_text("Metadata-Version: 2.1\nName: soft-lqr-example\nVersion: 0.1\n")
        (info / "entry_points.txt").write_text(
            '[safe_formation.controllers]\nsoft-lqr = custom_controller:SOFT_LQR\n')
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(
            [tmp, str(Path(__file__).resolve().parent), os.environ.get("PYTHONPATH", "")])}
        command = ["run", "--scenario", scenario, "--controller", "soft-lqr", "--video", "none",
                   "--out", str(Path(tmp) / "run")] + (["--steps", str(steps)] if steps else [])
        done = subprocess.run([sys.executable, "-c", "import sys; from baselines.cli import main; "
                               "sys.exit(main(sys.argv[1:]))", *command],
                              env=env, capture_output=True, text=True, check=True)
    return done.stdout


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="paper_sim", help="built-in name or .toml file")
    parser.add_argument("--gain", type=float, default=0.5, help="fraction of the LQR gain (default 0.5)")
    parser.add_argument("--fast", action="store_true", help="40 steps only")
    args = parser.parse_args(argv)

    registry.register_controller(SOFT_LQR)
    try:
        episode = run_episode(args.scenario, "soft-lqr", {"gain": args.gain}, seed=0,
                              steps=40 if args.fast else None)
    finally:
        registry.unregister_controller("soft-lqr")
    m = episode.metrics
    print(f"registered in-process: soft-lqr (gain {args.gain}) on {args.scenario}: {m['steps']} steps, "
          f"collisions {m['collisions']}, final formation error {m['final_formation_error_m']:.3f} m, "
          f"J_cl {m['closed_loop_cost']:.1f}")
    print("as an installed plug-in, `sldmpc run --controller soft-lqr`:")
    print(run_as_plugin(args.scenario, 40 if args.fast else None), end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
