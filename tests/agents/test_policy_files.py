"""Loading SL-DMPC policy files (``SLDMPC.load``, ``sldmpc run --controller sldmpc[-deployed] --policy``).

Documented behaviour (docs/errors.md): a valid file loads and acts exactly as the controller that saved it;
every bad file gives one ``ValueError`` in one line that names the file and what is wrong (the command line:
``sldmpc: error: cannot load SL-DMPC policy '<file>': <reason>``, exit 2); nothing is unpickled.
"""

from __future__ import annotations

import io
import json
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

import formation_env
from baselines import cli
from baselines.shaped_ac import ShapedACController
from formation_env.evaluation import rollout
from sldmpc_agents import policy_file
from sldmpc_agents.controller import SLDMPC, SLDMPCConfig
from sldmpc_agents.config import PREVIEW_DISTANCE

WEIGHTS = ("actor", "gain", "omega0", "omega1", "barrier_weight", "obstacle")


def _env():
    return formation_env.parallel_env("paper_real", duration=1.0)


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """(controller, path, its arrays and meta) of a valid policy for paper_real."""
    ctrl = SLDMPC.from_env(_env())
    path = ctrl.save(tmp_path_factory.mktemp("policy") / "policy.npz")
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    return ctrl, path, arrays, json.loads(str(arrays["meta"]))


def write_npz(path: Path, arrays: dict) -> Path:
    """An .npz of ``arrays`` (object arrays are pickled, as ``np.savez`` does)."""
    np.savez(path, **arrays)
    return path


def with_arrays(saved, path: Path, **changes) -> Path:
    """The saved policy with arrays replaced (None: removed)."""
    arrays = dict(saved[2])
    for k, v in changes.items():
        if v is None:
            arrays.pop(k)
        else:
            arrays[k] = v
    return write_npz(path, arrays)


def with_meta(saved, path: Path, meta=None, text: str | None = None, **changes) -> Path:
    """The saved policy with its meta replaced by ``text`` or ``meta`` or changed keys (None: removed)."""
    if text is None:
        meta = dict(saved[3]) if meta is None else meta
        for k, v in changes.items():
            if v is None:
                meta.pop(k)
            else:
                meta[k] = v
        text = json.dumps(meta)
    return with_arrays(saved, path, meta=np.array(text))


def with_config(saved, path: Path, **changes) -> Path:
    return with_meta(saved, path, config={**saved[3]["config"], **changes})


def assert_refused(path: Path, match: str, env=None) -> str:
    with pytest.raises(ValueError) as info:
        SLDMPC.load(path, env or _env())
    msg = str(info.value)
    assert msg.startswith(f"cannot load SL-DMPC policy {str(path)!r}: "), msg
    assert "\n" not in msg and len(msg) < 600, msg
    assert match in msg, msg
    return msg


# ---------------------------------------------------------------------------------------------- valid files

def test_valid_file_loads_with_the_same_weights_and_bit_identical_actions(saved):
    ctrl, path, _, _ = saved
    loaded = SLDMPC.load(path, _env())
    assert loaded.mode == "offline" and loaded.config == ctrl.config
    for name in WEIGHTS:
        np.testing.assert_array_equal(getattr(loaded.weights, name), getattr(ctrl.weights, name))
    ctrl.mode = "offline"
    a = rollout(_env(), ctrl, seed=3)
    b = rollout(_env(), loaded, seed=3)
    assert np.array_equal(a.actions, b.actions) and np.array_equal(a.poses, b.poses)


def test_file_without_obstacle_weights_loads_with_zero_obstacle_weights(saved, tmp_path):
    loaded = SLDMPC.load(with_arrays(saved, tmp_path / "old.npz", obstacle=None), _env())
    assert loaded.weights.obstacle.shape == saved[0].weights.obstacle.shape
    assert not loaded.weights.obstacle.any()


def test_file_written_before_the_speed_aware_pair_term_keeps_the_position_barrier(saved, tmp_path):
    meta = dict(saved[3])
    meta["config"] = {k: v for k, v in meta["config"].items()
                      if k not in ("robot_braking", "barrier_heading", "preview_distance")}
    loaded = SLDMPC.load(with_meta(saved, tmp_path / "old.npz", meta=meta), _env())
    assert loaded.config.robot_braking == 0.0 and loaded.config.barrier_heading == "error"
    assert loaded.config.preview_distance == 0.0
    assert SLDMPC.load(with_meta(saved, tmp_path / "old.npz", meta=meta), _env(), mode="online").config \
        .preview_distance == 0.0                                           # what it was trained and deployed with
    # a file that has the field keeps its value
    loaded = SLDMPC.load(with_config(saved, tmp_path / "new.npz", robot_braking=0.7), _env())
    assert loaded.config.robot_braking == 0.7


def test_content_decides_not_the_name(saved, tmp_path):
    renamed = tmp_path / "policy.zip"
    renamed.write_bytes(saved[1].read_bytes())
    assert SLDMPC.load(renamed, _env()).weights.finite()


def test_missing_file_is_file_not_found(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        SLDMPC.load(tmp_path / "nowhere.npz", _env())


# ---------------------------------------------------------------------------------------------- damaged files

def test_empty_file(tmp_path):
    path = tmp_path / "empty.npz"
    path.write_bytes(b"")
    assert_refused(path, "it is empty")


@pytest.mark.parametrize("keep", [10, 0.5, -30])
def test_truncated_file(saved, tmp_path, keep):
    raw = saved[1].read_bytes()
    n = keep if isinstance(keep, int) and keep > 0 else int(len(raw) * keep) if isinstance(keep, float) else \
        len(raw) + keep
    path = tmp_path / "cut.npz"
    path.write_bytes(raw[:n])
    assert_refused(path, "not an .npz archive")


def test_bit_flip_in_an_array_is_a_crc_error(saved, tmp_path):
    raw = bytearray(saved[1].read_bytes())
    at = raw.find(saved[0].weights.actor.tobytes())
    assert at > 0
    raw[at + 5] ^= 0x10
    path = tmp_path / "flipped.npz"
    path.write_bytes(bytes(raw))
    assert_refused(path, "Bad CRC-32")


def test_corrupt_compressed_member_is_refused(saved, tmp_path):
    path = tmp_path / "deflated.npz"
    np.savez_compressed(path, **saved[2])
    raw = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as z:
        info = z.getinfo("omega0.npy")
    start = info.header_offset + 30 + len(info.filename) + len(info.extra)
    for i in range(start + 4, start + 40):
        raw[i] ^= 0xA5
    path.write_bytes(bytes(raw))
    assert_refused(path, "is not readable (")        # zlib.error or BadZipFile, whatever the bytes give


@pytest.mark.parametrize("what", ["text", "npy", "random", "ppo-zip", "pickle"])
def test_files_that_are_not_policy_files(saved, tmp_path, what):
    path = tmp_path / {"text": "policy.txt", "ppo-zip": "model.zip"}.get(what, "policy.npz")
    if what == "text":
        path.write_text("actor = [1, 2]\n")
    elif what == "npy":
        with path.open("wb") as fh:
            np.save(fh, saved[2]["actor"])          # a bare .npy, which np.load would have loaded
    elif what == "random":
        path.write_bytes(np.random.default_rng(0).bytes(5000))
    elif what == "pickle":
        import pickle
        path.write_bytes(pickle.dumps({"actor": [1.0]}))
    else:
        with zipfile.ZipFile(path, "w") as z:
            z.writestr("data", "{}")
            z.writestr("policy.pth", b"\x00" * 10)
    assert_refused(path, "not an .npz archive" if what != "ppo-zip" else
                   "not an SL-DMPC policy file: it has entries ['data', 'policy.pth']")


def test_directory(tmp_path):
    (tmp_path / "dir.npz").mkdir()
    assert_refused(tmp_path / "dir.npz", "is a directory")


def test_file_over_the_size_cap(tmp_path):
    path = tmp_path / "huge.npz"
    with path.open("wb") as fh:                     # sparse: no disk or time spent
        fh.truncate(policy_file.MAX_POLICY_BYTES + 1)
    assert_refused(path, "larger than 256 MiB")


def test_zip_with_too_many_entries(tmp_path):
    path = tmp_path / "many.npz"
    with zipfile.ZipFile(path, "w") as z:
        for i in range(policy_file.MAX_ENTRIES + 1):
            z.writestr(f"x{i}.npy", b"")
    assert_refused(path, "zip directory has 65 entries")


def _npy(array: np.ndarray, header_shape=None, trailing: bytes = b"") -> bytes:
    buf = io.BytesIO()
    if header_shape is None:
        np.lib.format.write_array(buf, array, allow_pickle=False)
    else:
        np.lib.format.write_array_header_1_0(buf, {"descr": "<f8", "fortran_order": False, "shape": header_shape})
    return buf.getvalue() + trailing


def _zip_members(saved, path: Path, **members: bytes) -> Path:
    with zipfile.ZipFile(path, "w") as z:
        for name, arr in saved[2].items():
            z.writestr(f"{name}.npy", members.get(name, _npy(arr)))
    return path


def test_npy_header_claiming_a_huge_array_is_refused_before_reading(saved, tmp_path):
    path = _zip_members(saved, tmp_path / "bomb.npz", actor=_npy(saved[2]["actor"], header_shape=(10**12,)))
    assert_refused(path, "'actor' array is float64 with shape (1000000000000,), expected float64 with shape (2, 16, 2)")


def test_meta_header_over_the_cap_is_refused_before_reading(saved, tmp_path):
    buf = io.BytesIO()
    chars = policy_file.MAX_META_BYTES // 4 + 1
    np.lib.format.write_array_header_1_0(buf, {"descr": f"<U{chars}", "fortran_order": False, "shape": ()})
    path = _zip_members(saved, tmp_path / "meta.npz", meta=buf.getvalue())
    assert_refused(path, "its 'meta' is larger than 64 MiB")


def test_array_with_trailing_data(saved, tmp_path):
    path = _zip_members(saved, tmp_path / "trail.npz", gain=_npy(saved[2]["gain"], trailing=b"junk"))
    assert_refused(path, "'gain' array has data after its end")


def test_unexpected_entry(saved, tmp_path):
    assert_refused(with_arrays(saved, tmp_path / "extra.npz", critic=np.zeros(3)), "it has entries ['critic.npy']")


# ---------------------------------------------------------------------------------------------- arrays

@pytest.mark.parametrize("name", ["actor", "gain", "omega0", "omega1", "barrier_weight", "meta"])
def test_missing_array(saved, tmp_path, name):
    assert_refused(with_arrays(saved, tmp_path / "missing.npz", **{name: None}), f"it has no {name!r} array")


@pytest.mark.parametrize("dtype, shown", [(np.complex128, "complex128"), (object, "object"), (bool, "bool"),
                                          (np.int64, "int64"), (np.float32, "float32"), (">f8", ">f8")])
@pytest.mark.parametrize("name", ["actor", "barrier_weight", "obstacle"])
def test_wrong_dtype(saved, tmp_path, name, dtype, shown):
    bad = saved[2][name].astype(dtype)
    msg = assert_refused(with_arrays(saved, tmp_path / "dtype.npz", **{name: bad}), f"its {name!r} array is ")
    assert "expected float64" in msg and (shown in msg or np.dtype(dtype).name in msg), msg


@pytest.mark.parametrize("name, shape", [("actor", (3, 16, 2)), ("actor", (2, 2, 16)), ("gain", (2, 4, 2)),
                                         ("omega0", (2, 8)), ("omega1", (2, 9, 9)), ("barrier_weight", ()),
                                         ("barrier_weight", (3,)), ("obstacle", (2, 11, 2)), ("obstacle", (0,))])
def test_wrong_shape(saved, tmp_path, name, shape):
    msg = assert_refused(with_arrays(saved, tmp_path / "shape.npz", **{name: np.zeros(shape)}),
                         f"expected float64 with shape {saved[2][name].shape}")
    assert ("a float64 scalar" if shape == () else f"shape {shape}") in msg


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("name", WEIGHTS)
def test_non_finite_weights(saved, tmp_path, name, value):
    bad = saved[2][name].copy()
    bad.flat[-1] = value
    assert_refused(with_arrays(saved, tmp_path / "nan.npz", **{name: bad}), f"its {name!r} array is not finite")


def test_expected_shapes_are_those_of_the_scenarios_controller(saved, tmp_path):
    """A paper_sim policy loads for paper_sim; its (larger) arrays in a paper_real file are refused by shape."""
    sim_env = formation_env.parallel_env("paper_sim", duration=1.0)
    sim = SLDMPC.from_env(sim_env)
    path = sim.save(tmp_path / "sim.npz")
    loaded = SLDMPC.load(path, sim_env)
    for name in WEIGHTS:
        assert getattr(loaded.weights, name).shape == getattr(SLDMPC.from_env(sim_env).learner.w, name).shape
    assert_refused(path, "different graph (8 robots) than this scenario's (2 robots)")
    for name in WEIGHTS:
        bad = with_arrays(saved, tmp_path / "mixed.npz", **{name: getattr(sim.weights, name)})
        assert_refused(bad, f"expected float64 with shape {getattr(saved[0].learner.w, name).shape}")


# ---------------------------------------------------------------------------------------------- meta

@pytest.mark.parametrize("text, match", [
    ("{'format': 1", "its 'meta' is not JSON text"), ("", "its 'meta' is not JSON text"),
    ("[1, 2]", "its 'meta' is a list, not a JSON object"), ("null", "its 'meta' is null, not a JSON object"),
    ('"sldmpc-policy-v1"', "its 'meta' is a string, not a JSON object"), ("3", "its 'meta' is a number"),
    ("[" * 100_000 + "]" * 100_000, "RecursionError"),
])
def test_meta_not_a_json_object(saved, tmp_path, text, match):
    assert_refused(with_meta(saved, tmp_path / "meta.npz", text=text), match)


@pytest.mark.parametrize("meta", [np.array(b'{"format": 1}'), np.array(["{}"]), np.zeros(3), np.array(1)])
def test_meta_not_a_string(saved, tmp_path, meta):
    assert_refused(with_arrays(saved, tmp_path / "meta.npz", meta=meta), "expected a JSON string")


@pytest.mark.parametrize("key", ["config", "scenario", "agents", "adjacency", "pinning"])
def test_meta_key_missing(saved, tmp_path, key):
    assert_refused(with_meta(saved, tmp_path / "meta.npz", **{key: None}), f"its 'meta' has no {key!r}")


@pytest.mark.parametrize("key, value, match", [
    ("config", [1], "'config' must be an object, got a list"), ("scenario", 3, "'scenario' must be a string"),
    ("agents", "robot_0", "'agents' must be a list, got a string"), ("adjacency", {"a": 1}, "'adjacency' must be"),
    ("adjacency", [[0, "1"], [1, 0]], "list of lists of integers"), ("pinning", [1.0, 0.0], "list of integers"),
    ("adjacency", [[False, True], [True, False]], "list of lists of integers"),
])
def test_meta_key_wrong_type(saved, tmp_path, key, value, match):
    assert_refused(with_meta(saved, tmp_path / "meta.npz", **{key: value}), match)


@pytest.mark.parametrize("value", [None, "sldmpc-policy-v0", 1, ["sldmpc-policy-v1"]])
def test_meta_format(saved, tmp_path, value):
    assert_refused(with_meta(saved, tmp_path / "meta.npz", format=value), "expected 'sldmpc-policy-v1'")


def test_graph_of_another_scenario(saved, tmp_path):
    adj = saved[3]["adjacency"]
    other = [[1 - v if i != j else v for j, v in enumerate(row)] for i, row in enumerate(adj)]
    assert_refused(with_meta(saved, tmp_path / "adj.npz", adjacency=other), "different graph")
    assert_refused(with_meta(saved, tmp_path / "pin.npz", pinning=[1 - p for p in saved[3]["pinning"]]),
                   "different graph")
    assert_refused(with_meta(saved, tmp_path / "agents.npz", agents=["a", "b"]), "trained for agents ['a', 'b']")


@pytest.mark.parametrize("changes, match", [
    ({"bogus": 1}, "unknown SLDMPCConfig fields 'bogus'"),
    ({"mu": -1.0}, "SLDMPCConfig.mu must be > 0"),
    ({"mu": "0.5"}, "SLDMPCConfig.mu must be a finite number, got str"),
    ({"mu": True}, "SLDMPCConfig.mu must be a finite number, got True"),
    ({"mu": float("nan")}, "SLDMPCConfig.mu must be a finite number, got nan"),
    ({"scale_x": float("inf")}, "SLDMPCConfig.scale_x must be a finite number, got inf"),
    ({"sweeps": 1.5}, "SLDMPCConfig.sweeps must be an integer"),
    ({"guard": "yes"}, "SLDMPCConfig.guard must be true or false"),
    ({"learner": 3}, "SLDMPCConfig.learner must be a string"),
    ({"learner": "magic"}, "SLDMPCConfig.learner must be 'descent', 'paper' or 'none'"),
    ({"barrier_policy": False}, "needs learner='paper'"),
])
def test_config_values(saved, tmp_path, changes, match):
    msg = assert_refused(with_config(saved, tmp_path / "cfg.npz", **changes), "its meta 'config' is not valid: ")
    assert match in msg, msg


def test_config_integer_beyond_the_float_range(saved, tmp_path):
    text = json.dumps(saved[3]).replace('"mu": 0.5', '"mu": 1' + "0" * 400)
    assert_refused(with_meta(saved, tmp_path / "cfg.npz", text=text), "SLDMPCConfig.mu must be a finite number")


def test_config_missing_fields_take_defaults(saved, tmp_path):
    cfg = dict(saved[3]["config"])
    cfg.pop("gain_step_scale")
    assert SLDMPC.load(with_meta(saved, tmp_path / "cfg.npz", config=cfg), _env()).config == saved[0].config


def test_shaped_ac_load_gives_the_same_errors(saved, tmp_path):
    path = tmp_path / "cut.npz"
    path.write_bytes(saved[1].read_bytes()[:100])
    with pytest.raises(ValueError, match=f"cannot load SL-DMPC policy {str(path)!r}: it is not an .npz archive"):
        ShapedACController.load(path, _env())


# ---------------------------------------------------------------------------------------------- command line

@pytest.mark.parametrize("case", ["truncated", "nan", "meta-list", "shape", "directory"])
@pytest.mark.parametrize("controller", ["sldmpc", "sldmpc-deployed"])
def test_cli_one_line_error(saved, tmp_path, capsys, case, controller):
    path = tmp_path / "bad.npz"
    if case == "truncated":
        path.write_bytes(saved[1].read_bytes()[:-40])
    elif case == "nan":
        with_arrays(saved, path, gain=np.full_like(saved[2]["gain"], np.nan))
    elif case == "meta-list":
        with_meta(saved, path, text="[]")
    elif case == "shape":
        with_arrays(saved, path, barrier_weight=np.array(0.5))
    else:
        path.mkdir()
    code = cli.main(["run", "--scenario", "paper_real", "--controller", controller, "--policy", str(path),
                     "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and "Traceback" not in err[0], err
    assert err[0].startswith("sldmpc: error: ") and str(path) in err[0], err


def test_cli_console_script_one_line_error(saved, tmp_path):
    path = with_arrays(saved, tmp_path / "bad.npz", actor=saved[2]["actor"].astype(complex))
    exe = Path(sys.executable).with_name("sldmpc")
    proc = subprocess.run([str(exe), "run", "--scenario", "paper_real", "--controller", "sldmpc-deployed",
                           "--policy", str(path), "--out", str(tmp_path / "out")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    assert proc.stderr.strip() == (f"sldmpc: error: cannot load SL-DMPC policy {str(path)!r}: its 'actor' array is "
                                   "complex128 with shape (2, 16, 2), expected float64 with shape (2, 16, 2) (the "
                                   "shape this scenario's controller has)"), proc.stderr


def test_deployed_barrier_defaults_depend_on_the_mode(tmp_path):
    """None is resolved when the controller is built: the speed-aware pair term for an explicit policy without
    the online guard, the position barrier online, the heading derivative at the robot's position in every mode;
    a saved file records the values; bad values are refused."""
    env = _env()
    online = SLDMPC.from_env(env).config
    assert online.robot_braking == 0.0 and online.barrier_heading == "pose"
    assert SLDMPC.from_env(env, SLDMPCConfig(barrier_heading="error")).config.barrier_heading == "error"
    for mode in ("offline", "shielded"):
        cfg = SLDMPC.from_env(env, mode=mode).config
        assert cfg.robot_braking == 1.0 and cfg.barrier_heading == "pose"
    assert SLDMPC.from_env(env, SLDMPCConfig(barrier_heading="error"), mode="offline").config.barrier_heading == "error"
    assert SLDMPC.from_env(env, SLDMPCConfig(robot_braking=0.3), mode="offline").config.robot_braking == 0.3
    # the lane preview: online only, unless asked for
    assert online.preview_distance == PREVIEW_DISTANCE > 0
    assert SLDMPC.from_env(env, mode="offline").config.preview_distance == 0.0
    assert SLDMPC.from_env(env, SLDMPCConfig(preview_distance=1.0), mode="shielded").config.preview_distance == 1.0
    assert SLDMPCConfig.from_dict({"preview_distance": None}).preview_distance is None
    with pytest.raises(ValueError, match="preview_distance"):
        SLDMPCConfig.from_dict({"preview_distance": "far"})
    path = SLDMPC.from_env(env, mode="offline").save(tmp_path / "p.npz")
    meta = json.loads(str(np.load(path, allow_pickle=False)["meta"]))
    assert meta["config"]["robot_braking"] == 1.0
    assert SLDMPCConfig.from_dict({"robot_braking": None}).robot_braking is None
    assert SLDMPCConfig.from_dict({"robot_braking": 2}).robot_braking == 2.0
    for bad in (-1.0, "fast", True):
        with pytest.raises(ValueError, match="robot_braking"):
            SLDMPCConfig.from_dict({"robot_braking": bad})
    with pytest.raises(ValueError, match="robot_braking"):
        SLDMPCConfig(robot_braking=-0.5)
