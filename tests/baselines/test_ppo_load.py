"""Loading a PPO model zip without unpickling (baselines.ppo.load_policy): crafted and corrupt files."""

from __future__ import annotations

import base64
import io
import json
import pickle
import zipfile
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")

from baselines.ppo import PPOController, build_ppo, load_policy  # noqa: E402
from formation_env import FormationEnv, make_scenario  # noqa: E402
from baselines.cli import main  # noqa: E402


class _Touch:
    """Unpickling this creates ``path``: the proof-of-concept payload of the issue."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def _scenario():
    return make_scenario(2, obstacles=[(-2.0, 2.0, 0.25)], duration=1.0)


@pytest.fixture(scope="module")
def saved(tmp_path_factory) -> Path:
    """A model saved by the project's own training path (build_ppo + a few learning steps + save)."""
    model = build_ppo(_scenario(), seed=0, n_copies=1, ppo_kwargs=dict(n_steps=16, batch_size=32, n_epochs=1))
    model.learn(64)
    path = tmp_path_factory.mktemp("ppo") / "ppo.zip"
    model.save(path)
    return path


def rezip(src: Path, dst: Path, **entries: bytes | None) -> Path:
    """A copy of the zip ``src`` with some entries replaced (None: removed)."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for name in zin.namelist():
            if name not in entries:
                zout.writestr(name, zin.read(name))
        for name, data in entries.items():
            if data is not None:
                zout.writestr(name, data)
    return dst


def _data(path: Path) -> dict:
    with zipfile.ZipFile(path) as z:
        return json.loads(z.read("data"))


def _weights(path: Path) -> dict:
    with zipfile.ZipFile(path) as z:
        return torch.load(io.BytesIO(z.read("policy.pth")), weights_only=True)


def _pth(obj) -> bytes:
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def _serialized(obj) -> dict:
    return {":type:": "<class 'object'>", ":serialized:": base64.b64encode(pickle.dumps(obj)).decode()}


def test_a_trained_model_loads_and_acts_as_sb3_does(saved):
    from stable_baselines3 import PPO

    from baselines.ppo import policy_features
    env = FormationEnv(_scenario())
    obs, _ = env.reset(seed=0)
    feats = policy_features(env.model.observation, np.stack([obs[a] for a in env.possible_agents]))
    sb3, _ = PPO.load(saved, device="cpu").predict(feats.astype(np.float32), deterministic=True)
    ours = PPOController.from_env(env, saved).act(obs)
    np.testing.assert_array_equal(np.stack([ours[a] for a in env.possible_agents]),
                                  env.model.saturate(np.asarray(sb3, dtype=float)))
    assert PPOController.from_env(env, str(saved)[:-4]).act(obs).keys() == ours.keys()   # "ppo" finds "ppo.zip"


def test_the_crafted_payload_is_real(tmp_path):
    """The payload of the tests below does create its file when SB3's loader unpickles it."""
    from stable_baselines3.common.save_util import json_to_data
    marker = tmp_path / "pwned"
    json_to_data(json.dumps({"x": _serialized(_Touch(marker))}))
    assert marker.exists()


def test_a_serialized_policy_kwargs_is_refused_without_running_it(saved, tmp_path):
    marker = tmp_path / "pwned"
    data = _data(saved)
    data["policy_kwargs"] = _serialized(_Touch(marker))
    bad = rezip(saved, tmp_path / "bad.zip", data=json.dumps(data).encode())
    with pytest.raises(ValueError, match="policy_kwargs are not plain JSON"):
        load_policy(bad, FormationEnv(_scenario()).model)
    assert not marker.exists()


def test_serialized_entries_are_never_decoded(saved, tmp_path):
    """The payload in the spaces (which SB3 always pickles) is ignored: the policy is rebuilt from our classes."""
    marker = tmp_path / "pwned"
    data = _data(saved)
    for key in ("observation_space", "action_space", "policy_class", "lr_schedule"):
        data[key] = _serialized(_Touch(marker))
    bad = rezip(saved, tmp_path / "bad.zip", data=json.dumps(data).encode())
    load_policy(bad, FormationEnv(_scenario()).model)
    assert not marker.exists()


def test_a_pickled_object_in_policy_pth_is_refused(saved, tmp_path):
    marker = tmp_path / "pwned"
    bad = rezip(saved, tmp_path / "bad.zip", **{"policy.pth": _pth(_Touch(marker))})
    with pytest.raises(ValueError, match="not a readable"):
        load_policy(bad, FormationEnv(_scenario()).model)
    assert not marker.exists()


def _corrupt_files(saved: Path, tmp: Path) -> dict[str, Path]:
    raw = saved.read_bytes()
    files = {"empty": b"", "truncated": raw[: len(raw) // 2], "not a zip": b"hello world" * 10}
    with zipfile.ZipFile(saved) as z:
        info = z.getinfo("policy.pth")
    flipped = bytearray(raw)
    start = info.header_offset + 30 + len(info.filename) + 64          # inside policy.pth's stored bytes
    for k in range(start, start + 32):
        flipped[k] ^= 0xFF
    files["bit-flipped"] = bytes(flipped)
    out = {k: tmp / f"{k.replace(' ', '_')}.zip" for k in files}
    for k, p in out.items():
        p.write_bytes(files[k])
    npz = tmp / "policy.npz"
    np.savez(npz, w=np.zeros(3))
    out["npz"] = npz
    out["no data"] = rezip(saved, tmp / "nodata.zip", data=None)
    out["data is a list"] = rezip(saved, tmp / "list.zip", data=b"[1, 2]")
    out["data is null"] = rezip(saved, tmp / "null.zip", data=b"null")
    out["data not JSON"] = rezip(saved, tmp / "nojson.zip", data=b"\xff\xfe{")
    out["no policy.pth"] = rezip(saved, tmp / "nopth.zip", **{"policy.pth": None})
    w = _weights(saved)
    key = "action_net.weight"
    for name, value in {"scalar weight": torch.tensor(1.0), "wrong shape": torch.zeros(3, 64),
                        "complex weight": w[key].to(torch.complex64), "float64 weight": w[key].double(),
                        "nan weight": torch.full_like(w[key], float("nan"))}.items():
        out[name] = rezip(saved, tmp / f"{name.replace(' ', '_')}.zip", **{"policy.pth": _pth({**w, key: value})})
    out["missing weight"] = rezip(saved, tmp / "missing_w.zip",
                                  **{"policy.pth": _pth({k: v for k, v in w.items() if k != key})})
    out["weights not a dict"] = rezip(saved, tmp / "list_w.zip", **{"policy.pth": _pth([1, 2])})
    return out


def test_every_corrupt_file_is_one_value_error(saved, tmp_path):
    model = FormationEnv(_scenario()).model
    for name, path in _corrupt_files(saved, tmp_path).items():
        with pytest.raises(ValueError) as err:
            load_policy(path, model)
        assert "\n" not in str(err.value), name
    with pytest.raises(ValueError, match="does not exist"):
        load_policy(tmp_path / "nowhere.zip", model)


def test_another_scenario_layout_is_refused(saved):
    with pytest.raises(ValueError, match="max_observed_robots"):
        PPOController.from_env(FormationEnv("paper_sim"), saved)


@pytest.mark.parametrize("case", ["npz", "bit-flipped", "data is a list"])
def test_cli_run_and_compare_give_one_line(saved, tmp_path, capsys, case):
    path = _corrupt_files(saved, tmp_path)[case]
    for argv in (["run", "--scenario", "paper_sim", "--controller", "ppo", "--policy", str(path),
                  "--out", str(tmp_path / "run")],
                 ["compare", "--scenario", "paper_sim", "--controllers", "ppo", "--seeds", "0", "--steps", "2",
                  "--ppo-model", str(path), "--out", str(tmp_path / "cmp")]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("sldmpc: error: cannot load PPO model"), err


def test_torch_unpickling_message_loses_its_terminal_escapes(saved, tmp_path):
    """torch's weights-only refusal carries ``\\x1b[1m``; the command line's error line and status.json drop it."""
    from baselines.cli import _one_line
    from formation_env import report

    bad = rezip(saved, tmp_path / "bad.zip", **{"policy.pth": _pth(_Touch(tmp_path / "pwned"))})
    with pytest.raises(ValueError) as err:
        load_policy(bad, FormationEnv(_scenario()).model)
    line = _one_line(err.value)
    assert "\x1b[1m" in str(err.value)                   # the case is real: the loader passes torch's text on
    assert "Weights only load failed" in line and "\x1b" not in line and line.isprintable()
    with pytest.raises(ValueError):
        with report.RunStatus(tmp_path):
            raise err.value
    assert "\x1b" not in (tmp_path / "status.json").read_text(encoding="utf-8")
