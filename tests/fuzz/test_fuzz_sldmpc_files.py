"""Fuzzing SL-DMPC policy files given to ``SLDMPC.load`` (``sldmpc run --controller sldmpc --policy``).

Documented behaviour (docs/errors.md): a policy is loaded, and then every weight is float64, finite and of the
shape of the scenario's controller; or ``ValueError`` is raised, in one line naming the file. Nothing else
escapes; nothing is unpickled. The ``ci`` profile's 300 examples take about 1.5 s (about 5 ms an example).
"""

from __future__ import annotations

import io
import json
import tempfile
import zipfile
from pathlib import Path

import numpy as np
from hypothesis import event, given
from hypothesis import strategies as st

import formation_env
from sldmpc_agents.controller import SLDMPC

from .strategies import damaged_bytes, json_values

TMP = Path(tempfile.mkdtemp(prefix="fuzz_sldmpc_"))
ENV = formation_env.parallel_env("paper_real", duration=1.0)
REF = SLDMPC.from_env(ENV)
SAVED = REF.save(TMP / "policy.npz")
RAW = SAVED.read_bytes()
with np.load(SAVED, allow_pickle=False) as _z:
    ARRAYS = {k: _z[k] for k in _z.files}
META = json.loads(str(ARRAYS["meta"]))
WEIGHTS = ("actor", "gain", "omega0", "omega1", "barrier_weight", "obstacle")
SHAPES = {name: getattr(REF.weights, name).shape for name in WEIGHTS}

json_value = json_values()
DTYPES = ["<f8", ">f8", "<f4", "<f2", "<i8", "<u1", "?", "<c16", "<U3", "S2", "O", "V8"]


def _npz(arrays: dict) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


@st.composite
def random_arrays(draw, like: np.ndarray) -> np.ndarray:
    """An array of ``like``'s shape or a random one, of a random dtype, with random (maybe non-finite) values."""
    shape = like.shape if draw(st.booleans()) else tuple(draw(st.lists(st.integers(0, 20), max_size=3)))
    dtype = np.dtype(draw(st.sampled_from(DTYPES)))
    values = draw(st.sampled_from(["ref", "zeros", "nan", "inf", "random"]))
    base = np.resize(like, shape) if like.size and like.dtype.kind == "f" else np.zeros(shape)
    base = {"ref": base, "zeros": np.zeros(shape), "nan": np.full(shape, np.nan), "inf": np.full(shape, -np.inf),
            "random": np.random.default_rng(draw(st.integers(0, 2**16))).normal(0, 1e3, shape)}[values]
    with np.errstate(all="ignore"):
        return base.astype(dtype) if dtype.kind != "V" else np.zeros(shape, dtype)


@st.composite
def policy_files(draw) -> bytes:
    kind = draw(st.integers(0, 4))
    if kind == 0:                                           # byte damage: flips, truncation, insertion
        return draw(damaged_bytes(RAW))
    arrays = dict(ARRAYS)
    if kind == 1:                                           # one array replaced or removed
        name = draw(st.sampled_from(sorted(ARRAYS)))
        if draw(st.integers(0, 5)) == 0:
            arrays.pop(name)
        else:
            arrays[name] = draw(random_arrays(ARRAYS[name]))
    elif kind == 2:                                         # meta: a key (or a config field) changed or removed
        meta = json.loads(json.dumps(META))
        where = meta["config"] if draw(st.booleans()) else meta
        key = draw(st.sampled_from(sorted(where) + ["new"]))
        if draw(st.integers(0, 4)) == 0:
            where.pop(key, None)
        else:
            where[key] = draw(json_value)
        arrays["meta"] = np.array(json.dumps(meta))
    elif kind == 3:                                         # meta: random JSON, not JSON, or not a string
        choice = draw(st.sampled_from(["json", "text", "array"]))
        arrays["meta"] = {"json": lambda: np.array(json.dumps(draw(json_value))),
                          "text": lambda: np.array(draw(st.text(max_size=40))),
                          "array": lambda: draw(random_arrays(np.zeros(3)))}[choice]()
    else:                                                   # entries removed, or junk zip members
        raw = _npz(arrays)
        buf = io.BytesIO()
        with zipfile.ZipFile(io.BytesIO(raw)) as src, zipfile.ZipFile(buf, "w") as z:
            drop = set(draw(st.lists(st.sampled_from(src.namelist()), max_size=3)))
            for info in src.infolist():
                if info.filename not in drop:
                    z.writestr(info.filename, src.read(info.filename) if draw(st.integers(0, 4)) else
                               draw(st.binary(max_size=64)))
            if draw(st.booleans()):
                z.writestr(draw(st.sampled_from(["x.npy", "actor", "meta.npy.bak"])), draw(st.binary(max_size=32)))
        return buf.getvalue()
    return _npz(arrays)


@given(raw=policy_files(), suffix=st.sampled_from([".npz", ".zip", ""]))
def test_policy_files(raw, suffix):
    path = TMP / f"fuzzed{suffix}"
    path.write_bytes(raw)
    try:
        ctrl = SLDMPC.load(path, ENV)
    except ValueError as err:
        event("rejected")
        msg = str(err)
        assert "\n" not in msg and msg.startswith(f"cannot load SL-DMPC policy {str(path)!r}: "), msg
        return
    event("loaded")
    for name in WEIGHTS:
        w = getattr(ctrl.weights, name)
        assert w.dtype == np.float64 and w.shape == SHAPES[name] and np.isfinite(w).all(), name
