"""Fuzzing the ``sldmpc`` command line in-process (``baselines.cli.main([...])``).

Argument values, ranges, paths and files are drawn at random. The work itself (an episode, a comparison, a
sweep, training, reproduce, starting Ray) is replaced by a stub that raises :class:`Reached` and checks that
every count it was given is within :mod:`baselines.limits`. Documented behaviour: a command line either
reaches the work with bounded counts, or exits 0 (``--help``, ``status``), or exits 2 with exactly one line
``sldmpc: error: ...`` on stderr (no traceback, no terminal escape) and nothing on stdout.
"""

from __future__ import annotations

import contextlib
import io
import tempfile
from pathlib import Path

import numpy as np
from hypothesis import event, given, settings
from hypothesis import strategies as st

import baselines.backends
import baselines.compare
import baselines.sweep
import formation_env.runner
from baselines import cli, limits

TMP = Path(tempfile.mkdtemp(prefix="fuzz-cli-"))
FILES = TMP / "inputs"
FILES.mkdir()
(FILES / "bad.toml").write_text("dt = [0.05\n")
(FILES / "field.toml").write_text("name = 'x'\ndt = -1\n[formation]\noffsets = [[0, 0]]\ngraph = 'star'\n")
(FILES / "adir").mkdir()
(FILES / "empty.npz").write_bytes(b"")
(FILES / "noise.npz").write_bytes(np.random.default_rng(1).bytes(200))
(FILES / "escape.zip").write_bytes(b"\x1b[1mPK\x03\x04\x1b[0m")
np.savez(FILES / "other.npz", x=np.zeros(2))


class Reached(Exception):
    """The command line was accepted and the work would start now."""


def _bounded(**counts) -> None:
    for name, value in counts.items():
        if value is None:
            continue
        bound = {"steps": limits.MAX_STEPS, "workers": limits.max_workers(), "episodes": limits.MAX_EPISODES,
                 "timesteps": limits.MAX_TIMESTEPS, "ppo_timesteps": limits.MAX_TIMESTEPS,
                 "seed": limits.MAX_SEED, "seeds": limits.MAX_REPRODUCE_SEEDS,
                 "ablation_seeds": limits.MAX_REPRODUCE_SEEDS, "deploy_seeds": limits.MAX_REPRODUCE_SEEDS,
                 "validation_episodes": limits.MAX_VALIDATION_EPISODES, "gain_search": limits.MAX_GAIN_SEARCH,
                 "kappa": limits.MAX_KAPPA}[name]
        assert value <= bound, f"{name} = {value} accepted, bound {bound}"
    raise Reached


def _comparison(scn, names, seeds, out, *, steps=None, workers=1, ppo_timesteps=1, **_):
    assert len(seeds) <= limits.MAX_SEEDS and len(seeds) * len(names) <= limits.MAX_RUNS + len(names)
    assert all(0 <= s <= limits.MAX_SEED for s in seeds)
    _bounded(steps=steps, workers=workers, ppo_timesteps=ppo_timesteps)


def _sweep(family, seeds, names, out, *, steps=None, **_):
    assert len(seeds) * len(names) <= limits.MAX_RUNS
    _bounded(steps=steps)


def _episode(scn, name, options, *, seed=0, steps=None, **_):
    _bounded(seed=seed, steps=steps)


def _trainer(name):
    def train(scenario, out, **settings):
        _bounded(**{k: v for k, v in settings.items() if k in ("episodes", "seed", "timesteps", "kappa",
                                                               "validation_episodes", "gain_search", "workers")})
    return train


def _reproduce(out, *, seeds, ablation_seeds, episodes, deploy_seeds, workers, **_):
    _bounded(seeds=seeds, ablation_seeds=ablation_seeds, episodes=episodes, deploy_seeds=deploy_seeds,
             workers=workers)


_make_backend = baselines.backends.make_backend


def _backend(name="local", *, workers=1, address=None):
    if name == "ray":
        _bounded(workers=workers)
    return _make_backend(name, workers=workers, address=address)


@contextlib.contextmanager
def stubbed():
    import sldmpc_agents.experiments

    patches = [(baselines.compare, "run_comparison", _comparison), (baselines.sweep, "run_sweep", _sweep),
               (formation_env.runner, "run_episode", _episode), (cli, "_trainer", _trainer),
               (sldmpc_agents.experiments, "reproduce", _reproduce), (baselines.backends, "make_backend", _backend)]
    saved = [(mod, name, getattr(mod, name)) for mod, name, _ in patches]
    for mod, name, fake in patches:
        setattr(mod, name, fake)
    try:
        yield
    finally:
        for mod, name, orig in saved:
            setattr(mod, name, orig)


# ------------------------------------------------------------------------------------------ values
safe_text = st.text(st.characters(blacklist_characters="/.", blacklist_categories=("Cs",)), max_size=12)
counts = st.one_of(
    st.integers(-10, 10**13).map(str),
    st.integers(0, 3 * limits.MAX_EPISODES).map(str),
    st.sampled_from(["0", "1", "2", "-0", "+3", "1.5", "1e3", "1e400", "nan", "inf", "-inf", "0x10", "١", "²",
                     " 7 ", "", "9" * 31, str(limits.MAX_SEED), str(limits.MAX_SEED + 1), str(limits.MAX_STEPS),
                     str(limits.MAX_EPISODES + 1), "3_000"]),
    st.text(max_size=6),
)
ranges = st.lists(st.tuples(st.integers(-2, 10**11), st.integers(-2, 10**11)), min_size=1, max_size=3).map(
    lambda rs: ",".join(f"{a}-{b}" if b % 3 else str(a) for a, b in rs))
seed_specs = st.one_of(ranges, counts, st.sampled_from(["0-9", "0,3,5", "0-2,7", "5-1", "1,1", "0-", ",", "0--1",
                                                        f"0-{limits.MAX_SEEDS - 1}", f"0-{limits.MAX_SEEDS}"]))
files = st.one_of(st.sampled_from([str(p) for p in sorted(FILES.iterdir())] + [str(FILES / "missing.npz"), "",
                                                                               "x" * 5000, "a\0b"]), safe_text)
scenarios = st.one_of(st.just("paper_sim"), st.sampled_from(["paper_sim", "paper_real", "nope", str(FILES / "bad.toml"),
                                       str(FILES / "field.toml"), str(FILES / "adir"), "", "x" * 4000, "../x"]),
                      safe_text)
outs = st.one_of(safe_text.map(lambda t: str(TMP / "o" / t)),
                 st.sampled_from([str(FILES / "other.npz"), str(FILES / "other.npz" / "x"), "", "/proc/version/x"]))
controllers = st.sampled_from(["lqr", "cbf", "dmpc", "sldmpc", "sldmpc-u0", "sldmpc-deployed", "ppo", "ppo-lag",
                               "nope", "", "LQR"])
controller_lists = st.one_of(st.just("lqr"), controllers, st.lists(controllers, max_size=4).map(",".join), safe_text)

FLAGS = {
    "run": {"--scenario": scenarios, "--controller": controllers, "--mode": st.sampled_from(
        ["online", "offline", "shielded", "sqp-p3", "fast", ""]), "--policy": files, "--seed": counts,
            "--start": st.sampled_from(["fixed", "random", "x"]), "--steps": counts,
            "--video": st.sampled_from(["none", "gif", "avi"]), "--out": outs},
    "train": {"--scenario": scenarios, "--episodes": counts, "--seed": counts, "--validation-episodes": counts,
              "--gain-search": counts, "--workers": counts, "--out": st.one_of(outs.map(lambda o: o + ".npz"), outs)},
    "train-ppo": {"--scenario": scenarios, "--timesteps": counts, "--seed": counts, "--kappa": counts,
                  "--shaping": st.sampled_from(["ipf", "apf", "x"]), "--tensorboard": outs,
                  "--out": st.one_of(outs.map(lambda o: o + ".zip"), outs)},
    "compare": {"--scenario": scenarios, "--controllers": controller_lists, "--seeds": seed_specs,
                "--start": st.sampled_from(["random", "fixed", "both", "x"]), "--steps": counts, "--workers": counts,
                "--ppo-model": files, "--ppo-timesteps": counts, "--sldmpc-policy": files,
                "--policy": st.tuples(controllers, files).map("=".join) | safe_text, "--kappa": counts,
                "--backend": st.sampled_from(["local", "ray", "x"]), "--address": st.sampled_from(["auto", "", "x"]),
                "--out": outs},
    "sweep": {"--family": st.sampled_from(["mixed", "x"]), "--seeds": seed_specs, "--controllers": controller_lists,
              "--steps": counts, "--workers": counts, "--backend": st.sampled_from(["local", "ray", "x"]),
              "--out": outs},
    "reproduce": {"--out": outs, "--seeds": counts, "--ablation-seeds": counts, "--episodes": counts,
                  "--deploy-seeds": counts, "--workers": counts, "--backend": st.sampled_from(["local", "ray"])},
    "status": {},
}
REQUIRED = {"run": ("--scenario", "--out"), "train": ("--scenario", "--out"), "train-ppo": ("--scenario", "--out"),
            "compare": ("--scenario", "--out"), "sweep": ("--family", "--out"), "reproduce": ("--out",)}


@st.composite
def command_lines(draw) -> list[str]:
    command = draw(st.sampled_from(sorted(FLAGS)))
    if command == "status":
        return ["status", *draw(st.lists(st.one_of(outs, files), min_size=0, max_size=2))]
    flags = FLAGS[command]
    chosen = set(draw(st.lists(st.sampled_from(sorted(flags)), max_size=5)))
    if draw(st.integers(0, 9)):          # mostly keep the required flags, so the values are what gets tested
        chosen |= set(REQUIRED[command])
    argv = [command]
    for flag in sorted(chosen):
        argv += [flag, draw(flags[flag])]
    if draw(st.integers(0, 14)) == 0:
        argv.insert(draw(st.integers(0, len(argv))), draw(st.sampled_from(["--bogus", "-x", "--", "extra", "-h"])))
    return argv


@settings(max_examples=200)
@given(argv=command_lines())
def test_command_lines(argv):
    err, out = io.StringIO(), io.StringIO()
    # in TMP: a relative default (reproduce's runs/reproduce) must not land in the repository
    with stubbed(), contextlib.chdir(TMP), contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        try:
            code = cli.main(argv)
        except Reached:
            event("accepted")
            return
    text = err.getvalue()
    assert "Traceback" not in text
    if code == 0:
        event("help or status")
        assert "-h" in argv or "--help" in argv or argv[0] == "status", (argv, text)
        return
    event("refused")
    lines = text.splitlines()
    assert code == 2, (argv, code, text)
    assert len(lines) == 1 and lines[0].startswith("sldmpc: error: "), (argv, text)
    assert lines[0].isprintable() and "\x1b" not in lines[0], lines[0]
    assert out.getvalue() == "", out.getvalue()
