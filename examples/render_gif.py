"""Make the formation env, drive it with the LQR formation controller and write a GIF, headless.

    python examples/render_gif.py --out runs/example.gif           # the whole 60 s episode of paper_sim
    python examples/render_gif.py --fast --out runs/example.gif    # 40 steps (what the test suite runs)

No window opens: ``render_mode="rgb_array"`` draws on an off-screen surface, and SDL's dummy drivers are set
before pygame is imported.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")

import formation_env  # noqa: E402  (after the SDL settings)
from formation_env import registry  # noqa: E402
from formation_env.evaluation import rollout  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="paper_sim", help="built-in name or .toml file")
    parser.add_argument("--out", default="runs/example.gif", help="GIF (or .mp4) to write")
    parser.add_argument("--fast", action="store_true", help="40 steps only")
    args = parser.parse_args(argv)

    env = formation_env.parallel_env(args.scenario, render_mode="rgb_array")
    controller = registry.build("lqr", env).controller          # any registered name works here
    traj = rollout(env, controller, seed=0, max_steps=40 if args.fast else None, render_every=2)
    path = formation_env.save_video(traj.frames, args.out, fps=env.metadata["render_fps"] // 2)
    print(f"wrote {path}: {len(traj.frames)} frames of shape {traj.frames[0].shape}")
    env.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
