"""Strict reading of SL-DMPC policy files (``SLDMPC.save``; ``SLDMPC.load`` names the file in every error).

A policy file is an uncompressed ``.npz`` (a zip of ``.npy`` members) holding the float64 arrays ``actor``,
``gain``, ``omega0``, ``omega1``, ``barrier_weight``, optionally ``obstacle`` (files written before the relative
features have none), and ``meta``: one JSON object as a 0-d unicode array (``format``, ``config``, ``scenario``,
``agents``, ``adjacency``, ``pinning`` and any ``extra`` keys of ``save``).

Nothing is unpickled and nothing is read before it is known to fit: the file is at most
:data:`MAX_POLICY_BYTES`, its zip directory at most :data:`MAX_ENTRIES` entries, ``meta`` at most
:data:`MAX_META_BYTES`, and each weight's ``.npy`` header must give float64 and the shape the scenario's
controller has before its data is read, so a crafted header or a zip bomb never allocates more than the
arrays the scenario needs. Everything wrong is one :class:`PolicyFileError` (a ``ValueError``) whose message
says what is wrong, without the file name (the caller adds it).
"""

from __future__ import annotations

import json
import reprlib
import struct
import zipfile
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from .config import SLDMPCConfig
from .learner import Weights

__all__ = ["DISTILLED_FORMAT", "DISTILLED_V1", "MAX_META_BYTES", "MAX_POLICY_BYTES", "POLICY_FORMAT", "PolicyArchive", "PolicyFileError",
           "config_from_meta"]

POLICY_FORMAT = "sldmpc-policy-v1"
MAX_POLICY_BYTES = 256 * 2**20
"""Largest policy file read. A file holds about 3 KiB of weights a robot, and its ``meta`` the dense adjacency
(12 bytes a robot pair: 3 characters of 4 bytes), so with :data:`MAX_META_BYTES` the caps allow policies of up
to about M = 2,300 robots."""
MAX_META_BYTES = 64 * 2**20
"""Largest ``meta`` member (a unicode array: 4 bytes a character)."""
MAX_ENTRIES = 64
"""Most zip entries read (a policy file has 7)."""

WEIGHT_NAMES = ("actor", "gain", "omega0", "omega1", "barrier_weight", "obstacle")
OPTIONAL_WEIGHTS = frozenset({"obstacle"})
NET_ARRAYS = ("net_mean", "net_std", "net_w1", "net_b1", "net_w2", "net_b2")
"""The arrays of a distilled policy file (:mod:`sldmpc_agents.distill`), besides ``meta``."""
ENTRIES = frozenset(f"{name}.npy" for name in WEIGHT_NAMES + NET_ARRAYS + ("meta",))
DISTILLED_FORMAT = "sldmpc-distilled-v2"
"""A distilled policy's format: v2 records its gate (``meta["gate"]``: ``kind`` "margin" or "gradient", ``bounds``
[s_lo, s_hi]) and its network reads the constraint margin too."""
DISTILLED_V1 = "sldmpc-distilled-v1"
"""The first distilled format (no ``gate``: the gradient gate; 25 inputs); such files still load."""
DISTILLED_FORMATS = (DISTILLED_V1, DISTILLED_FORMAT)
DISTILLED_META = {"format": str, "config": dict, "robot_type": dict, "team_size": list, "inputs": list,
                  "reference_modes": list, "gain_scale": float, "hidden": int}
"""The keys of a distilled policy's ``meta`` and their JSON types."""
MAX_HIDDEN = 4096
META_TYPES = {"format": str, "config": dict, "scenario": str, "agents": list, "adjacency": list, "pinning": list}
"""The keys of ``meta``; a policy of more than :data:`DENSE_META_MAX` robots has ``edges`` (a list of ``[j, i]``
pairs, as :attr:`formation_env.Graph.edges`) in place of the dense ``adjacency``."""
DENSE_META_MAX = 1024
"""Largest team whose ``meta`` holds the dense adjacency (M^2 entries); larger ones store the edge list."""
_JSON_NAMES = {dict: "an object", list: "a list", str: "a string", bool: "a boolean", int: "a number",
               float: "a number", type(None): "null"}
_SHOW = reprlib.Repr()
_SHOW.maxlevel, _SHOW.maxstring, _SHOW.maxother, _SHOW.maxlong = 3, 60, 60, 40
_SHOW.maxlist = _SHOW.maxdict = 6
_EOCD = b"PK\x05\x06"
_EOCD_FORMAT = "<4s4H2LH"   # signature, disk numbers, entries (this disk, total), directory size, offset, comment


class PolicyFileError(ValueError):
    """What is wrong with a policy file (the message does not name the file)."""


def one_line(text: str, limit: int = 120) -> str:
    """``text`` on one line, cut to ``limit`` characters."""
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[:limit - 3] + "..."


def short(value) -> str:
    """A value from the file for a message: a ``repr`` bounded in depth and length, on one line."""
    return one_line(_SHOW.repr(value))


def error_name(err: BaseException) -> str:
    """``zipfile.BadZipFile``, ``zlib.error``, ``EOFError``: the exception's type as a reader would look it up."""
    kind = type(err)
    return kind.__qualname__ if kind.__module__ == "builtins" else f"{kind.__module__}.{kind.__qualname__}"


def json_type(value) -> str:
    return _JSON_NAMES.get(type(value), type(value).__name__)


@contextmanager
def _parsing(what: str) -> Iterator[None]:
    """Whatever the zip, zlib and .npy parsers raise on a damaged file becomes a PolicyFileError on ``what``."""
    try:
        yield
    except PolicyFileError:
        raise
    except Exception as err:  # noqa: BLE001 - an outside file: any parser failure means "not readable"
        raise PolicyFileError(f"{what} is not readable ({error_name(err)}: {one_line(err)})") from None


def _zip_directory(path: Path) -> tuple[int, int]:
    """(entries, directory size) of the zip's end-of-central-directory record, found as ``zipfile`` finds it
    (the last 22 bytes, else the last signature in the 64 KiB comment window), so a file cannot make
    ``zipfile`` parse a huge directory."""
    with path.open("rb") as fh:
        fh.seek(0, 2)
        size = fh.tell()
        fh.seek(max(0, size - (1 << 16) - 22))
        tail = fh.read()
    at = len(tail) - 22 if tail[-22:-18] == _EOCD else tail.rfind(_EOCD)
    if at < 0 or len(tail) - at < 22:
        raise PolicyFileError("it is not an .npz archive (no zip end-of-directory record: truncated, or not a zip)")
    _, _, _, _, entries, dir_size, _, _ = struct.unpack(_EOCD_FORMAT, tail[at:at + 22])
    return entries, dir_size


# what a policy file written before a field existed was trained with (see config_from_meta)
_PREDATED = {"robot_braking": 0.0, "barrier_heading": "error", "preview_distance": 0.0, "lookahead_circle": "full"}


def config_from_meta(data) -> SLDMPCConfig:
    """The :class:`SLDMPCConfig` of a file's ``meta["config"]`` (see :meth:`SLDMPCConfig.from_dict`).

    Fields a file predates take the value that reproduces the policy it was trained as, not today's default:
    ``robot_braking`` 0 (the position-only pair barrier), ``barrier_heading`` ``"error"``, ``preview_distance``
    0 (no lane preview), ``lookahead_circle`` ``"full"``."""
    if isinstance(data, dict):
        data = {**_PREDATED, **data}
    try:
        return SLDMPCConfig.from_dict(data)
    except ValueError as err:
        raise PolicyFileError(f"its meta 'config' is not valid: {err}") from None


def _int_lists(value, depth: int) -> bool:
    """Whether ``value`` is a list of integers (depth 1) or a list of such lists (depth 2)."""
    if not isinstance(value, list):
        return False
    if depth == 1:
        return all(isinstance(v, int) and not isinstance(v, bool) for v in value)
    return all(_int_lists(v, depth - 1) for v in value)


class PolicyArchive:
    """An open policy file: :meth:`meta` (checked against a model) and :meth:`weights` (against the shapes of a
    controller built for that model). Use as a context manager."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if self.path.is_dir():
            raise PolicyFileError("it is a directory, not a policy file")
        size = self.path.stat().st_size
        if size == 0:
            raise PolicyFileError("it is empty")
        if size > MAX_POLICY_BYTES:
            raise PolicyFileError(f"it is larger than {MAX_POLICY_BYTES // 2**20} MiB")
        with _parsing("it is not an .npz archive: its zip directory"):
            entries, dir_size = _zip_directory(self.path)
            if entries > MAX_ENTRIES or dir_size > MAX_ENTRIES * 1024:
                raise PolicyFileError(f"its zip directory has {entries} entries in {dir_size} bytes (an SL-DMPC "
                                      f"policy file has {len(ENTRIES)} entries)")
            self._zip = zipfile.ZipFile(self.path)
        names = self._zip.namelist()
        unknown = sorted(set(names) - ENTRIES)
        if unknown:
            self._zip.close()
            raise PolicyFileError(f"it is not an SL-DMPC policy file: it has entries {short(unknown)} (a policy file "
                                  f"has only {', '.join(sorted(ENTRIES))})")

    def __enter__(self) -> "PolicyArchive":
        return self

    def __exit__(self, *exc) -> None:
        self._zip.close()

    def has(self, name: str) -> bool:
        return f"{name}.npy" in self._zip.namelist()

    def _read(self, name: str, check: Callable[[tuple, np.dtype], None]) -> np.ndarray:
        """The array ``name``, read only after ``check(shape, dtype)`` of its ``.npy`` header passed."""
        if not self.has(name):
            raise PolicyFileError(f"it has no {name!r} array (not an SL-DMPC policy file)")
        info = self._zip.getinfo(f"{name}.npy")
        with _parsing(f"its {name!r} array"):
            with self._zip.open(info) as fh:
                version = np.lib.format.read_magic(fh)
                if version not in ((1, 0), (2, 0)):
                    raise PolicyFileError(f"its {name!r} array has .npy version {version}, expected 1.0 or 2.0")
                header = np.lib.format.read_array_header_1_0 if version == (1, 0) else \
                    np.lib.format.read_array_header_2_0
                shape, _, dtype = header(fh)
            check(shape, dtype)
            with self._zip.open(info) as fh:
                array = np.lib.format.read_array(fh, allow_pickle=False)
                if fh.read(1):                  # also reaches the member's end, where zipfile checks the CRC
                    raise PolicyFileError(f"its {name!r} array has data after its end")
        return array

    def raw_meta(self) -> dict:
        """The ``meta`` JSON object, unchecked beyond being one."""
        def check(shape, dtype):
            if shape != () or dtype.kind != "U":
                raise PolicyFileError(f"its 'meta' array is {dtype} {shape}, expected a JSON string (a 0-d unicode "
                                      "array)")
            if dtype.itemsize > MAX_META_BYTES:
                raise PolicyFileError(f"its 'meta' is larger than {MAX_META_BYTES // 2**20} MiB")

        text = str(self._read("meta", check)[()])
        try:
            meta = json.loads(text)
        except (ValueError, RecursionError) as err:
            raise PolicyFileError(f"its 'meta' is not JSON text ({error_name(err)}: {one_line(err)})") from None
        if not isinstance(meta, dict):
            raise PolicyFileError(f"its 'meta' is {json_type(meta)}, not a JSON object")
        return meta

    def meta(self, model) -> dict:
        """The ``meta`` object, checked: the keys of :data:`META_TYPES` with their JSON types, ``format`` =
        :data:`POLICY_FORMAT`, and ``adjacency``, ``pinning``, ``agents`` those of ``model``."""
        meta = self.raw_meta()
        if meta.get("format") != POLICY_FORMAT:
            raise PolicyFileError(f"it has format {short(meta.get('format'))}, expected {POLICY_FORMAT!r}")
        sparse = "adjacency" not in meta and "edges" in meta
        for key, kind in META_TYPES.items():
            if sparse and key == "adjacency":
                key = "edges"
            if key not in meta:
                raise PolicyFileError(f"its 'meta' has no {key!r}")
            if not isinstance(meta[key], kind):
                raise PolicyFileError(f"its meta {key!r} must be {_JSON_NAMES[kind]}, got {json_type(meta[key])} "
                                      f"{short(meta[key])}")
        if sparse:
            if not _int_lists(meta["edges"], 2) or not _int_lists(meta["pinning"], 1):
                raise PolicyFileError("its meta 'edges' must be a list of [j, i] integer pairs and 'pinning' a list "
                                      f"of integers, got {short(meta['edges'])} and {short(meta['pinning'])}")
            if meta["edges"] != model.graph.edges.tolist() or \
                    meta["pinning"] != model.graph.pinning.astype(int).tolist():
                raise PolicyFileError(f"it was trained on a different graph ({len(meta['pinning'])} robots, "
                                      f"{len(meta['edges'])} edges) than this scenario's ({model.num_robots} robots, "
                                      f"{model.graph.num_edges} edges): edges and pinning must match")
        elif not _int_lists(meta["adjacency"], 2) or not _int_lists(meta["pinning"], 1):
            raise PolicyFileError("its meta 'adjacency' must be a list of lists of integers and 'pinning' a list of "
                                  f"integers, got {short(meta['adjacency'])} and {short(meta['pinning'])}")
        elif len(meta["adjacency"]) != model.num_robots or \
                meta["adjacency"] != model.graph.adjacency.astype(int).tolist() or \
                meta["pinning"] != model.graph.pinning.astype(int).tolist():
            raise PolicyFileError(f"it was trained on a different graph ({len(meta['adjacency'])} robots) than "
                                  f"this scenario's ({model.num_robots} robots): adjacency and pinning must match")
        if meta["agents"] != list(model.agents):
            raise PolicyFileError(f"it was trained for agents {short(meta['agents'])}, this scenario has "
                                  f"{short(list(model.agents))}")
        return meta

    def distilled_meta(self) -> dict:
        """The ``meta`` of a distilled policy file, checked: the keys of :data:`DISTILLED_META` with their JSON
        types (whether the policy applies to a scenario is :func:`sldmpc_agents.distill.check_applies`)."""
        meta = self.raw_meta()
        for key, kind in DISTILLED_META.items():
            if key not in meta:
                raise PolicyFileError(f"its 'meta' has no {key!r}")
            ok = isinstance(meta[key], (int, float)) and not isinstance(meta[key], bool) if kind is float else \
                isinstance(meta[key], kind) and not (kind is int and isinstance(meta[key], bool))
            if not ok:
                raise PolicyFileError(f"its meta {key!r} must be {_JSON_NAMES[kind]}, got {json_type(meta[key])} "
                                      f"{short(meta[key])}")
        if not _int_lists(meta["team_size"], 1) or len(meta["team_size"]) != 2:
            raise PolicyFileError(f"its meta 'team_size' must be [min, max], got {short(meta['team_size'])}")
        if not 1 <= meta["hidden"] <= MAX_HIDDEN:
            raise PolicyFileError(f"its meta 'hidden' must be 1 to {MAX_HIDDEN}, got {meta['hidden']}")
        if not (np.isfinite(meta["gain_scale"]) and meta["gain_scale"] > 0):
            raise PolicyFileError(f"its meta 'gain_scale' must be > 0, got {short(meta['gain_scale'])}")
        if meta["format"] == DISTILLED_V1:
            meta = {**meta, "gate": {"kind": "gradient", "bounds": [0.0, 1.0]}}
        gate = meta.get("gate")
        if not isinstance(gate, dict) or gate.get("kind") not in ("margin", "gradient"):
            raise PolicyFileError(f"its meta 'gate' must be {{'kind': 'margin' or 'gradient', 'bounds': [lo, hi]}}, "
                                  f"got {short(gate)}")
        b = gate.get("bounds")
        if not (isinstance(b, list) and len(b) == 2 and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                            for v in b) and -1.0 <= b[0] < b[1] <= 1.0):
            raise PolicyFileError(f"its meta gate 'bounds' must be [lo, hi] with -1 <= lo < hi <= 1, got {short(b)}")
        return meta

    def net_arrays(self, inputs: int, hidden: int) -> list[np.ndarray]:
        """The network arrays of a distilled policy (:data:`NET_ARRAYS`), each float64, finite and of the shape
        ``inputs`` and ``hidden`` give."""
        shapes = {"net_mean": (inputs,), "net_std": (inputs,), "net_w1": (inputs, hidden), "net_b1": (hidden,),
                  "net_w2": (hidden, 2), "net_b2": (2,)}
        out = []
        for name in NET_ARRAYS:
            want = shapes[name]

            def check(shape, dtype, name=name, want=want):
                if dtype != np.float64 or shape != want:
                    raise PolicyFileError(f"its {name!r} array is {dtype} with shape {shape}, expected float64 with "
                                          f"shape {want}")

            arr = self._read(name, check)
            if not np.isfinite(arr).all():
                raise PolicyFileError(f"its {name!r} array is not finite (NaN or inf)")
            out.append(arr)
        if not (out[1] > 0).all():
            raise PolicyFileError("its 'net_std' array must be > 0")
        return out

    def weights(self, expected: Weights) -> Weights:
        """The weights, each float64, finite and of the shape of the same array in ``expected`` (the default
        weights of a controller built for the scenario); ``obstacle`` may be absent (None)."""
        arrays = {}
        for name in WEIGHT_NAMES:
            if name in OPTIONAL_WEIGHTS and not self.has(name):
                arrays[name] = None
                continue
            want = getattr(expected, name).shape

            def check(shape, dtype, name=name, want=want):
                if dtype != np.float64 or shape != want:
                    got = f"a {dtype} scalar" if shape == () else f"{dtype} with shape {shape}"
                    raise PolicyFileError(f"its {name!r} array is {got}, expected float64 with shape {want} (the "
                                          "shape this scenario's controller has)")

            arrays[name] = self._read(name, check)
            if not np.isfinite(arrays[name]).all():
                raise PolicyFileError(f"its {name!r} array is not finite (NaN or inf)")
        return Weights(**arrays)
