"""The one report module: every file a run writes, and the few lines it prints.

* :func:`atomic_paths` / :func:`atomic_write`: the ONE way files are written (metrics, trajectories, plots,
  GIF/MP4, tables, policy files). The writer fills a temporary file in the destination folder (same
  suffix, so format detection by extension still works), which is then renamed into place: a reader or an
  interrupted run never sees a half-written file.
* :func:`prepare_out_dir`: creates an output folder and checks that it is writable, before any work.
* :class:`RunStatus`: ``status.json`` in a run folder: ``"running"`` (process id, heartbeat) at the start, then
  ``"complete"``, ``"interrupted"`` (Ctrl-C) or ``"failed"``; :func:`read_status` tells a dead ``running`` run
  (killed) from a live one, and :func:`remove_temporaries` cleans what a killed writer left.
* :func:`write_episode_files`: ``metrics.json``, ``trajectory.npz``, ``trajectories.png``, ``errors.png``,
  ``rollout.gif`` of one episode. :func:`summary`: a few human-readable lines of its metrics.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import math
import os
import re
import secrets
import socket
import threading
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

__all__ = ["GIF_SPEEDUP", "HEARTBEAT_S", "MAX_GIF_FRAMES", "OutputError", "RunStatus", "STALE_AFTER_S",
           "atomic_paths", "atomic_write", "check_interrupt", "clean_message", "gif_every", "interrupt_requested", "note_interrupt",
           "prepare_out_dir", "read_status", "remove_temporaries", "summary", "write_episode_files", "write_json",
           "write_text"]

MAX_GIF_FRAMES = 300
"""The GIF keeps at most this many frames; longer episodes keep every n-th step."""
GIF_SPEEDUP = 2.0
"""GIF playback speed relative to simulated time (2: a 60 s episode plays in 30 s)."""


class OutputError(ValueError):
    """An output path is unusable (empty, not a folder, not writable)."""


# A Ctrl-C does not always arrive as KeyboardInterrupt: a library can catch it mid-call and raise something else
# (numpy's structured-array comparison turns it into "TypeError: Cannot compare structured arrays", CasADi into a
# RuntimeError). The SIGINT handler of the command line records that it fired, so whatever exception follows is
# reported as the interruption it is, not as a failed run.
_INTERRUPTED = threading.Event()


def note_interrupt(seen: bool = True) -> None:
    """Record that the user asked to stop (Ctrl-C) — or, with ``seen=False``, clear the record."""
    if seen:
        _INTERRUPTED.set()
    else:
        _INTERRUPTED.clear()


def interrupt_requested() -> bool:
    """Whether :func:`note_interrupt` was called (and not cleared) in this process."""
    return _INTERRUPTED.is_set()


def check_interrupt() -> None:
    """Raise KeyboardInterrupt if a Ctrl-C was recorded: long loops call it at safe points, because Python drops
    a KeyboardInterrupt raised inside a weakref callback or ``__del__`` ("Exception ignored in ...", seen with a
    sweep that then ran on), and only the record survives."""
    if _INTERRUPTED.is_set():
        raise KeyboardInterrupt


# ------------------------------------------------------------------------------------------ atomic writes
@contextlib.contextmanager
def atomic_paths(*paths: str | os.PathLike) -> Iterator[list[Path]]:
    """Temporary paths beside ``paths`` (same folder and suffix), renamed onto them when the block succeeds.

    The temporary names share one random stem, so a writer that derives a sidecar with
    ``Path.with_suffix`` (``x.npz`` -> ``x.json``) finds its partner. Temporaries the writer did not create
    are skipped; on an exception every temporary is removed and no destination is touched.

    Usage::

        with atomic_paths(out / "policy.npz", out / "policy.json") as (npz, js):
            save(npz)                     # writes npz and npz.with_suffix(".json")
    """
    dests = [Path(p) for p in paths]
    tag = secrets.token_hex(4)
    tmps = [d.with_name(f".{d.stem}.{tag}.tmp{d.suffix}") for d in dests]
    try:
        yield tmps
    except BaseException:
        for t in tmps:
            t.unlink(missing_ok=True)
        raise
    for t, d in zip(tmps, dests):
        if t.exists():
            os.replace(t, d)


def atomic_write(path: str | os.PathLike, write: Callable[[Path], Any]) -> Path:
    """``write(tmp)`` then rename ``tmp`` onto ``path`` (see :func:`atomic_paths`); returns ``path``."""
    with atomic_paths(path) as (tmp,):
        write(tmp)
    return Path(path)


def write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) atomically."""
    return atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))


def write_json(path: str | os.PathLike, data: Any, indent: int | None = 2) -> Path:
    """Write ``data`` as strict JSON (no NaN) plus a newline, atomically."""
    return write_text(path, json.dumps(data, indent=indent, allow_nan=False) + "\n")


# ------------------------------------------------------------------------------------------ folders
def prepare_out_dir(path: str | os.PathLike | None, what: str = "--out") -> Path:
    """Create the folder ``path`` (and parents) and check that files can be written into it.

    Raises:
        OutputError: empty path, an existing non-folder, or a folder that cannot be created or written.
    """
    if path is None or str(path).strip() == "":
        raise OutputError(f"{what} must name a folder, got {'' if path is None else str(path)!r}")
    shown = clean_message(path)
    shown = repr(shown if len(shown) <= 80 else shown[:70] + "...")
    if "\0" in str(path):
        raise OutputError(f"{what} {shown} is not a valid path (it contains a NUL character)")
    out = Path(path)
    try:
        if out.exists() and not out.is_dir():
            raise OutputError(f"{what} {shown} exists and is not a directory")
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".write-test-{secrets.token_hex(4)}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as err:
        raise OutputError(f"{what} {shown} is not writable ({err.strerror or err})") from None
    return out


HEARTBEAT_S = 10.0
"""A running run rewrites the heartbeat time of its ``status.json`` this often [s]."""
STALE_AFTER_S = 60.0
"""A ``running`` status whose heartbeat is older than this [s] (or whose process is gone) was interrupted."""

_ESCAPES = re.compile(r"\x1b\[[0-?]*[ -/]*[@-~]|\x1b\][^\x07\x1b]*(?:\x07|\x1b\\)?|\x1b[@-_]?|\x9b[0-?]*[ -/]*[@-~]")
_CONTROL = re.compile(r"[\x00-\x1f\x7f-\x9f\u2028\u2029]")
_TEMPORARY = re.compile(r"\..+\.[0-9a-f]{8}\.tmp(\.[^/]*)?|\.write-test-[0-9a-f]{8}")


def clean_message(text: object) -> str:
    """``text`` as one printable line: terminal escapes (``\\x1b[1m``) and control characters removed,
    whitespace runs (newlines included) collapsed to one space."""
    return " ".join(_CONTROL.sub(" ", _ESCAPES.sub("", str(text))).split())


class RunStatus:
    """``status.json`` of a run folder, as a context manager.

    Writes ``{"status": "running", "started": ..., "pid": ..., "host": ..., "heartbeat": ...}`` on entry,
    refreshes ``heartbeat`` every :data:`HEARTBEAT_S` seconds from a background thread while the run lasts,
    and on exit writes ``"complete"``, ``"interrupted"`` (KeyboardInterrupt, or any exception after
    :func:`note_interrupt`) or ``"failed"`` (any other exception, with its one-line message, terminal escapes removed). Extra fields (e.g. the command) are kept
    in every version. A run killed outright (SIGKILL, power loss) leaves ``running``: :func:`read_status`
    reports it as ``interrupted`` once its process is gone or its heartbeat is older than
    :data:`STALE_AFTER_S`.

    Entering also removes the temporary files an interrupted writer left in the folder (``.<name>.<tag>.tmp.<ext>``
    of :func:`atomic_paths`, e.g. a half-encoded ``.rollout.1a2b3c4d.tmp.gif``), unless another live run
    holds the folder.
    """

    FILE = "status.json"

    def __init__(self, folder: str | os.PathLike, **info: Any) -> None:
        self.folder = Path(folder)
        self.path = self.folder / self.FILE
        self.info = {k: v for k, v in info.items() if v is not None}
        self.started = _now()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._final = False

    def _write(self, status: str, **more: Any) -> None:
        with self._lock:
            if self._final:
                return
            self._final = status != "running"
            write_json(self.path, {"status": status, "started": self.started, "pid": os.getpid(),
                                   "host": socket.gethostname(), "heartbeat": _now(), **self.info, **more})

    def _beat(self) -> None:
        while not self._stop.wait(HEARTBEAT_S):
            try:
                self._write("running")
            except OSError:           # a full disk or a removed folder must not kill the run
                pass

    def __enter__(self) -> "RunStatus":
        previous = read_status(self.folder)
        if previous is None or not previous.get("live") or previous.get("pid") == os.getpid():
            remove_temporaries(self.folder)
        self._write("running")
        self._thread = threading.Thread(target=self._beat, name="status-heartbeat", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        if exc_type is None:
            self._write("complete", finished=_now())
        elif issubclass(exc_type, KeyboardInterrupt) or interrupt_requested():
            self._write("interrupted", finished=_now())
        else:
            self._write("failed", finished=_now(), error=clean_message(exc) or exc_type.__name__)


def remove_temporaries(folder: str | os.PathLike) -> list[Path]:
    """Delete the temporary files of :func:`atomic_paths` (and write probes) left in ``folder``; returns them."""
    gone = []
    try:
        entries = list(Path(folder).iterdir())
    except OSError:
        return gone
    for p in entries:
        if _TEMPORARY.fullmatch(p.name) and p.is_file():
            try:
                p.unlink()
                gone.append(p)
            except OSError:
                pass
    return gone


def _process_alive(pid: Any) -> bool:
    if isinstance(pid, bool) or not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, OSError):
        return True           # it exists (another user's), or we cannot tell: not proof of death
    return True


def read_status(folder: str | os.PathLike, now: datetime.datetime | None = None) -> dict | None:
    """The ``status.json`` of ``folder`` (None if absent), with a stale ``running`` reported as ``interrupted``.

    A ``running`` status is stale when it was written on this host by a process that no longer exists, or
    when its heartbeat (``started`` for files written before heartbeats) is older than
    :data:`STALE_AFTER_S`. The returned dict gains ``live`` (True only for a running run that is not stale)
    and, for a stale one, ``"status": "interrupted"`` and ``"stale": <why>``; the file is not changed.
    An unreadable or malformed file gives ``{"status": "unreadable", "error": ...}``.
    """
    path = Path(folder) / RunStatus.FILE
    try:
        raw = path.read_bytes()[:1_000_000]
    except FileNotFoundError:
        return None
    except OSError as err:
        return {"status": "unreadable", "error": clean_message(err.strerror or err), "live": False}
    try:
        data = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as err:
        return {"status": "unreadable", "error": f"not JSON ({clean_message(err)[:80]})", "live": False}
    if not isinstance(data, dict):
        return {"status": "unreadable", "error": f"a JSON {type(data).__name__}, not an object", "live": False}
    data = dict(data)
    data["live"] = False
    if data.get("status") != "running":
        return data
    now = now or datetime.datetime.now(datetime.timezone.utc)
    beat = _parse_time(data.get("heartbeat")) or _parse_time(data.get("started"))
    age = None if beat is None else (now - beat).total_seconds()
    same_host = data.get("host") == socket.gethostname()
    if same_host and not _process_alive(data.get("pid")):
        data.update(status="interrupted", stale=f"process {data.get('pid')} is gone")
    elif age is None or age > STALE_AFTER_S:
        data.update(status="interrupted", stale="no heartbeat" if age is None else
                    f"last heartbeat {age:.0f} s ago (a running run beats every {HEARTBEAT_S:g} s)")
    else:
        data["live"] = True
    return data


def _parse_time(text: Any) -> datetime.datetime | None:
    if not isinstance(text, str):
        return None
    try:
        t = datetime.datetime.fromisoformat(text)
    except ValueError:
        return None
    return t if t.tzinfo is not None else t.replace(tzinfo=datetime.timezone.utc)


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


# ------------------------------------------------------------------------------------------ episode files
def gif_every(steps: int) -> int:
    """Keep every n-th frame so a ``steps``-step episode gives at most :data:`MAX_GIF_FRAMES` frames."""
    return max(1, math.ceil(steps / MAX_GIF_FRAMES))


def write_episode_files(out: str | os.PathLike, traj, model, metrics: dict, *,
                        files: Sequence[str] = ("metrics", "trajectory"), title: str | None = None,
                        render_every: int = 1) -> dict[str, Path]:
    """Write the requested files of one episode into the folder ``out`` (which must exist).

    Args:
        out: the run folder.
        traj: the :class:`formation_env.evaluation.Trajectory`.
        model: the env's :class:`formation_env.FormationModel`.
        metrics: the JSON-ready metrics dict.
        files: any of ``"metrics"`` (metrics.json), ``"trajectory"`` (trajectory.npz), ``"plots"``
            (trajectories.png, errors.png), ``"gif"`` / ``"mp4"`` (rollout.gif / rollout.mp4 from ``traj.frames``).
        title: plot title.
        render_every: the frame interval of ``traj.frames`` (sets the GIF's frame rate).

    Returns:
        file name -> path, in the order written.
    """
    out = Path(out)
    written: dict[str, Path] = {}

    def put(name: str, write: Callable[[Path], Any]) -> None:
        written[name] = atomic_write(out / name, write)

    if "metrics" in files:
        written["metrics.json"] = write_json(out / "metrics.json", metrics)
    if "plots" in files:
        from .plotting import plot_errors, plot_trajectories
        put("trajectories.png", lambda p: plot_trajectories(traj, model, p, title=title))
        put("errors.png", lambda p: plot_errors(traj, model, p, title=title))
    if "trajectory" in files:
        put("trajectory.npz", traj.save)
    for kind in ("gif", "mp4"):
        if kind in files and traj.frames:
            from .video import save_video
            fps = max(1, min(50, round(GIF_SPEEDUP / (model.dt * render_every))))
            put(f"rollout.{kind}", lambda p: save_video(traj.frames, p, fps, progress=f"encoding rollout.{kind}"))
    return written


# ------------------------------------------------------------------------------------------ text
def _fmt(x: float | None, unit: str = "", digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    return f"{x:.{digits}f}{(' ' + unit) if unit else ''}"


def summary(metrics: dict) -> str:
    """A few human-readable lines of an :func:`~formation_env.metrics.episode_metrics` result."""
    c = metrics["compute_ms_per_step"]
    mode = f" ({metrics['mode']})" if metrics.get("mode") else ""
    return "\n".join([
        f"{metrics['scenario']}: {metrics['controller']}{mode}, seed {metrics['seed']}, "
        f"{metrics['steps']} steps ({metrics['duration_s']:.1f} s)",
        f"  success: {'yes' if metrics['success'] else 'no'} | collisions: {metrics['collisions']} "
        f"(obstacle {metrics['obstacle_collisions']}, robot {metrics['robot_collisions']}) | "
        f"constraint violations: {metrics['constraint_violations']}",
        f"  final formation error: {_fmt(metrics['final_formation_error_m'], 'm')} | "
        f"min obstacle clearance: {_fmt(metrics['min_obstacle_clearance_m'], 'm')} | "
        f"min robot distance: {_fmt(metrics['min_robot_distance_m'], 'm')}",
        *([f"  stalls: longest {_fmt(metrics['max_stall_s'], 's')}, {metrics['stalled_robots']} robot(s) stalled, "
           f"{metrics['robots_far_at_end']} ending > 1 m from their slot"] if "max_stall_s" in metrics else []),
        f"  compute per step: median {_fmt(c['median'], 'ms')}, p95 {_fmt(c['p95'], 'ms')}, "
        f"max {_fmt(c['max'], 'ms')}",
    ])
