"""Fuzzing PPO model files given to ``baselines.ppo.load_policy`` (``sldmpc run --controller ppo --policy``).

Documented behaviour: a policy is loaded, or ``ValueError`` is raised (one line); nothing in the file is ever
unpickled (a payload that would create a marker file never does).
"""

from __future__ import annotations

import base64
import io
import json
import pickle
import tempfile
import zipfile
from pathlib import Path

import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st

pytest.importorskip("stable_baselines3")
torch = pytest.importorskip("torch")

from baselines.ppo import build_ppo, load_policy  # noqa: E402
from formation_env import FormationEnv, make_scenario  # noqa: E402

from .strategies import damaged_bytes, json_values  # noqa: E402

TMP = Path(tempfile.mkdtemp(prefix="fuzz_ppo_"))
MARKER = TMP / "pwned"
SCN = make_scenario(2, duration=1.0)
MODEL = FormationEnv(SCN).model
SAVED = TMP / "ppo.zip"
build_ppo(SCN, seed=0, n_copies=1, ppo_kwargs=dict(n_steps=16, batch_size=32)).save(SAVED)
RAW = SAVED.read_bytes()
with zipfile.ZipFile(SAVED) as _z:
    ENTRIES = {n: _z.read(n) for n in _z.namelist()}
DATA = json.loads(ENTRIES["data"])
WEIGHTS = torch.load(io.BytesIO(ENTRIES["policy.pth"]), weights_only=True)


class _Touch:
    def __reduce__(self):
        return (open, (str(MARKER), "w"))


PAYLOAD = {":type:": "<class 'object'>", ":serialized:": base64.b64encode(pickle.dumps(_Touch())).decode()}
json_value = json_values(st.just(PAYLOAD))


def _zip(entries: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for name, data in entries.items():
            z.writestr(name, data)
    return buf.getvalue()


def _pth(obj) -> bytes:
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


@st.composite
def model_files(draw) -> bytes:
    kind = draw(st.integers(0, 4))
    if kind == 0:                                           # byte damage: flips, truncation, insertion
        return draw(damaged_bytes(RAW))
    entries = dict(ENTRIES)
    if kind == 1:                                           # data: a key changed (maybe to the payload)
        data = dict(DATA)
        key = draw(st.sampled_from(sorted(DATA) + ["policy_kwargs", "formation_features", "use_sde", "new"]))
        data[key] = draw(json_value)
        entries["data"] = json.dumps(data).encode()
    elif kind == 2:                                         # data: not an object / not JSON / removed
        choice = draw(st.sampled_from(["list", "null", "text", "binary", "remove"]))
        if choice == "remove":
            entries.pop("data")
        else:
            entries["data"] = {"list": b"[1, 2]", "null": b"null", "text": b"{'a': 1",
                               "binary": draw(st.binary(max_size=40))}[choice]
    elif kind == 3:                                         # weights: one tensor replaced
        key = draw(st.sampled_from(sorted(WEIGHTS)))
        ref = WEIGHTS[key]
        new = draw(st.sampled_from(["scalar", "shape", "complex", "double", "nan", "inf", "int", "drop", "object"]))
        w = dict(WEIGHTS)
        if new == "drop":
            w.pop(key)
        elif new == "object":
            w[key] = _Touch()
        else:
            w[key] = {"scalar": lambda: torch.tensor(1.0), "shape": lambda: torch.zeros(ref.numel() + 1),
                      "complex": lambda: ref.to(torch.complex64), "double": lambda: ref.double(),
                      "nan": lambda: torch.full_like(ref, float("nan")), "inf": lambda: torch.full_like(ref, float("inf")),
                      "int": lambda: ref.to(torch.int32)}[new]()
        entries["policy.pth"] = _pth(w) if new != "object" else pickle.dumps(w)
    else:                                                   # entries removed or junk entries
        for name in draw(st.lists(st.sampled_from(sorted(ENTRIES)), max_size=3)):
            entries.pop(name, None)
        if draw(st.booleans()):
            entries["policy.pth"] = draw(st.binary(max_size=64))
    return _zip(entries)


@settings(max_examples=max(1, settings.default.max_examples // 3))     # ~30 ms an example: torch loads
@given(raw=model_files(), suffix=st.sampled_from([".zip", ".npz", ""]))
def test_model_files(raw, suffix):
    path = TMP / f"model{suffix}"
    path.write_bytes(raw)
    try:
        load_policy(path, MODEL)
        event("loaded")
    except ValueError as err:
        event("rejected")
        assert "\n" not in str(err), err
    assert not MARKER.exists(), "a pickled payload ran"
