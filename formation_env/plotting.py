"""Paper-style figures of a recorded episode, shared by every controller.

* :func:`plot_trajectories`: the paths in the plane (Fig. 2 of the paper): robots of the same formation
  column share a colour, obstacles are black discs with their constraint circle dashed, and a few
  formation snapshots show the robots and the communication graph.
* :func:`plot_errors`: the formation errors e_x, e_y, e_theta, e_v of every robot over time (Fig. 4).
* :func:`plot_compare_trajectories`: the paths of several controllers on the same scenario, one panel each.

Under ``formation.transform`` every snapshot also shows the slots in force (hollow squares joined in rank order),
the snapshots include the moment each change of shape is fully in force, and the error plot shades the changes.

Figures are built on :class:`matplotlib.figure.Figure` with the Agg canvas, never through ``pyplot``, so
plotting works headless, touches no global backend state and leaks no open figures. matplotlib is
imported only when a plot is made.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .formation import slot_positions
from .metrics import obstacle_distance_series, obstacle_timing, stall_series

__all__ = ["default_snapshot_times", "plot_compare_trajectories", "plot_errors", "plot_trajectories"]

_DPI = 150
# Column colours (blue, red, green, ...): the paper colours robots by formation column.
_COLUMN_COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf")


def _figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=_DPI)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=_DPI, bbox_inches="tight")
    return path


def _columns(model) -> tuple[np.ndarray, np.ndarray]:
    """Column index of every robot (robots with the same lateral offset d_i,y) and the column offsets.

    Columns are numbered from the left (+y) so that column 0 is the left file, as in spec §2.1.
    """
    lat = np.round(np.asarray(model.offsets, float)[:, 1], 6)
    values = np.unique(lat)[::-1]
    return np.searchsorted(-values, -lat), values


def _robot_colors(m: int) -> list:
    from matplotlib import colormaps

    cmap = colormaps["tab10"] if m <= 10 else colormaps["turbo"]
    return [cmap(i if m <= 10 else i / max(m - 1, 1)) for i in range(m)]


def _extent(trajs, model, pad: float = 1.0) -> tuple[float, float, float, float]:
    pts = [np.asarray(t.poses)[..., :2].reshape(-1, 2) for t in trajs]
    pts += [np.asarray(t.reference)[:, :2] for t in trajs]
    cons = model.constraints
    if cons.num_obstacles:
        r = cons.obstacle_constraint_radii[:, None]
        pts += [cons.obstacle_centers - r, cons.obstacle_centers + r]
    allp = np.concatenate(pts)
    (x0, y0), (x1, y1) = allp.min(axis=0) - pad, allp.max(axis=0) + pad
    # A minimum height keeps long straight runs readable at equal aspect.
    min_h = (x1 - x0) / 9.0
    if y1 - y0 < min_h:
        yc = 0.5 * (y0 + y1)
        y0, y1 = yc - 0.5 * min_h, yc + 0.5 * min_h
    return float(x0), float(x1), float(y0), float(y1)


def default_snapshot_times(traj, model, min_gap: float = 3.0) -> list[float]:
    """t = 0, the moment of closest approach to each obstacle, the moment each change of shape is fully in force,
    and the final time (merged if < min_gap apart)."""
    times = traj.times
    cand = [0.0]
    if model.constraints.num_obstacles:
        d = obstacle_distance_series(traj, model).min(axis=1)          # (T, K_obs)
        cand += [float(times[k]) for k in np.argmin(d, axis=0)]
    for w in model.shape_weights[:, :len(times)]:
        if (w >= 1.0).any():
            cand.append(float(times[int(np.argmax(w >= 1.0))]))
    cand.append(float(times[-1]))
    out: list[float] = []
    for t in sorted(cand):
        if not out or t - out[-1] >= min_gap:
            out.append(t)
        elif t == times[-1]:
            out[-1] = t  # keep the final formation rather than a nearby earlier one
    return out


def _legend_below(ax, handles=None, labels=None) -> None:
    """Legend centred under the axes, a fixed distance below the x label (whatever the figure height)."""
    from matplotlib.transforms import offset_copy

    if handles is None:
        handles, labels = ax.get_legend_handles_labels()
    below = offset_copy(ax.transAxes, fig=ax.figure, x=0.0, y=-0.45, units="inches")
    ax.legend(handles, labels, loc="upper center", bbox_to_anchor=(0.5, 0.0), bbox_transform=below, ncol=4,
              fontsize=7, frameon=False)


def _draw_obstacles(ax, model, label: bool = True) -> None:
    from matplotlib.patches import Circle

    cons = model.constraints
    for o in range(cons.num_obstacles):
        c = cons.obstacle_centers[o]
        ax.add_patch(Circle(c, cons.obstacle_radii[o], facecolor="black", edgecolor="black", zorder=4,
                            label="obstacle" if (label and o == 0) else None))
        ax.add_patch(Circle(c, cons.obstacle_constraint_radii[o], fill=False, edgecolor="black", lw=0.9,
                            ls=(0, (4, 3)), zorder=4,
                            label=r"constraint radius $r_o$" if (label and o == 0) else None))


def _draw_paths(ax, traj, model, snapshot_times, legend: bool = True) -> None:
    from matplotlib.collections import LineCollection

    poses = np.asarray(traj.poses, float)
    ref = np.asarray(traj.reference, float)
    m = poses.shape[1]
    col, values = _columns(model)
    colors = [_COLUMN_COLORS[c % len(_COLUMN_COLORS)] for c in col]
    ax.plot(ref[:, 0], ref[:, 1], color="0.45", lw=1.0, ls="--", zorder=1, label="reference (leader)")
    seen = set()
    for i in range(m):  # one line per robot: matplotlib draws one artist per path anyway
        lab = None
        if legend and col[i] not in seen:
            seen.add(col[i])
            lab = f"column {col[i] + 1} ($d_y$ = {values[col[i]]:+g} m)"
        ax.plot(poses[:, i, 0], poses[:, i, 1], color=colors[i], lw=1.2, zorder=2, label=lab)
    # Start markers with robot numbers, so the disordered start can be read.
    ax.scatter(poses[0, :, 0], poses[0, :, 1], s=16, facecolors="white", edgecolors=colors, lw=1.0, zorder=5)
    if m <= 16:
        for i in range(m):
            ax.annotate(str(i + 1), poses[0, i, :2], xytext=(-7, 0), textcoords="offset points", fontsize=6,
                        ha="right", va="center", color=colors[i])
    _draw_obstacles(ax, model, label=legend)
    # Stalls: where a robot stood (< 0.05 m/s) more than 0.5 m from its slot, one mark per second of it
    stalled = stall_series(traj, model)
    if stalled.any():
        every = max(int(round(1.0 / traj.dt)), 1)
        kk, ii = np.nonzero(stalled)
        keep = (kk % every) == 0
        ax.scatter(poses[kk[keep], ii[keep], 0], poses[kk[keep], ii[keep], 1], s=28, marker="x", color="crimson",
                   linewidths=1.0, zorder=7, label="stalled (< 0.05 m/s, > 0.5 m from slot)" if legend else None)
    g = model.graph
    times = traj.times
    for n, t in enumerate(snapshot_times):
        k = int(np.clip(np.round(t / traj.dt), 0, len(times) - 1))
        p = poses[k, :, :2]
        src, dst = g.edge_src, g.edge_dst
        segs = np.stack((p[src], p[dst]), axis=1)
        ax.add_collection(LineCollection(segs, colors="0.25", linewidths=0.6, zorder=3,
                                         label="graph edges (snapshot)" if (legend and n == 0) else None))
        ax.scatter(p[:, 0], p[:, 1], s=14, c=colors, edgecolors="black", linewidths=0.4, zorder=6)
        if model.shape_changes:
            _draw_slots_in_force(ax, model, ref[k], k, legend and n == 0)
        ax.scatter(ref[k, 0], ref[k, 1], s=30, marker="*", color="black", zorder=6,
                   label="leader (snapshot)" if (legend and n == 0) else None)
        ax.annotate(f"t = {times[k]:.1f} s", (p[:, 0].mean(), p[:, 1].max()), xytext=(0, 6),
                    textcoords="offset points", ha="center", fontsize=7, color="0.2")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(True, lw=0.3, alpha=0.5)


def _draw_slots_in_force(ax, model, q_r: np.ndarray, k: int, label: bool) -> None:
    """The slots in force at step k (hollow squares), joined in rank order (forward, then left first)."""
    d = model.offsets_at(k)
    slots = slot_positions(q_r[:2], q_r[2], d)
    order = np.lexsort((np.arange(len(d)), -d[:, 1], -d[:, 0]))
    ax.plot(slots[order, 0], slots[order, 1], color="0.35", lw=0.5, ls=":", zorder=5)
    ax.scatter(slots[:, 0], slots[:, 1], s=22, marker="s", facecolors="none", edgecolors="0.2", linewidths=0.6,
               zorder=5, label="slots in force (snapshot)" if label else None)


def plot_trajectories(traj, model, path, title: str | None = None,
                      snapshot_times: list[float] | None = None) -> Path:
    """Fig. 2-like plot of the robots' paths.

    Args:
        traj: the recorded :class:`~formation_env.evaluation.Trajectory`.
        model: the scenario's :class:`~formation_env.FormationModel`.
        path: output file (the extension picks the format, e.g. ``.png``, ``.pdf``).
        title: figure title.
        snapshot_times: times [s] at which the formation (robots and graph edges) is drawn; default:
            the start, the closest approach to each obstacle and the end.

    Returns:
        The written path.
    """
    snaps = default_snapshot_times(traj, model) if snapshot_times is None else list(snapshot_times)
    x0, x1, y0, y1 = _extent([traj], model)
    width = 13.0
    fig = _figure(width, max(2.2, width * (y1 - y0) / (x1 - x0) + 1.2))
    ax = fig.add_subplot(1, 1, 1)
    _draw_paths(ax, traj, model, snaps)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    if title:
        ax.set_title(title, fontsize=10)
    _legend_below(ax)
    return _save(fig, path)


def plot_errors(traj, model, path, title: str | None = None) -> Path:
    """Fig. 4-like plot: e_x, e_y, e_theta, e_v (spec §1.4) of every robot over time, four stacked panels.

    The intervals in which the formation meets an obstacle (``[t_enter, t_clear]`` of
    :func:`formation_env.metrics.obstacle_timing`) are shaded.

    Args:
        traj: the recorded trajectory (its ``errors`` (K + 1, M, 4) are plotted).
        model: the scenario's model (for the obstacle intervals).
        path: output file.
        title: figure title.

    Returns:
        The written path.
    """
    e = np.asarray(traj.errors, float)
    t = traj.times
    m = e.shape[1]
    colors = _robot_colors(m)
    fig = _figure(8.0, 8.0)
    axes = fig.subplots(4, 1, sharex=True)
    labels = (r"$e_x$ [m]", r"$e_y$ [m]", r"$e_\theta$ [rad]", r"$e_v$ [m/s]")
    spans = [(w["t_enter_s"], w["t_clear_s"] if w["t_clear_s"] is not None else float(t[-1]))
             for w in obstacle_timing(traj, model) if w["t_enter_s"] is not None]
    changing = model.shape_weights[:, :len(t)].max(axis=0) > 0 if model.shape_changes else np.zeros(len(t), bool)
    for c, ax in enumerate(axes):
        for n, (a, b) in enumerate(spans):
            ax.axvspan(a, b, color="0.88", zorder=0, lw=0,
                       label="obstacle avoidance" if (c == 0 and n == 0) else None)
        if changing.any():
            ax.fill_between(t[:len(changing)], 0, 1, where=changing, transform=ax.get_xaxis_transform(),
                            color="#fdd9a0", alpha=0.5, zorder=0, lw=0,
                            label="change of shape (formation.transform)" if c == 0 else None)
        for i in range(m):
            ax.plot(t, e[:, i, c], color=colors[i], lw=1.0, label=f"robot {i + 1}" if c == 0 else None)
        ax.axhline(0.0, color="black", lw=0.5)
        ax.set_ylabel(labels[c])
        ax.grid(True, lw=0.3, alpha=0.5)
    axes[-1].set_xlabel("t [s]")
    axes[-1].set_xlim(float(t[0]), float(t[-1]))
    if m <= 16:
        axes[0].legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), ncol=1 if m <= 8 else 2, fontsize=7,
                       frameon=False)
    if title:
        axes[0].set_title(title, fontsize=10)
    fig.align_ylabels(axes)
    return _save(fig, path)


def plot_compare_trajectories(trajs: dict, model, path, title: str | None = None) -> Path:
    """The paths of several controllers on one scenario, one panel per controller, shared axes.

    Long, flat scenes (width > 2x height) are stacked vertically, others placed side by side.

    Args:
        trajs: controller name -> recorded trajectory (all of the same scenario).
        model: the scenario's model.
        path: output file.
        title: figure title.

    Returns:
        The written path.
    """
    if not trajs:
        raise ValueError("plot_compare_trajectories needs at least one trajectory, got an empty dict")
    names = list(trajs)
    x0, x1, y0, y1 = _extent(list(trajs.values()), model)
    n = len(names)
    wide = (x1 - x0) > 2.0 * (y1 - y0)
    aspect = (y1 - y0) / (x1 - x0)
    # Size the figure so the equal-aspect panels fill it (no blank bands between panels).
    if wide:
        width, left, right = 13.0, 0.08, 0.98
        ax_h = width * (right - left) * aspect
        gap, top, bottom = 0.35, 0.55, 0.6          # [in]: panel titles, figure title, x label
        height = n * ax_h + (n - 1) * gap + top + bottom
        fig = _figure(width, height)
        axes = fig.subplots(n, 1, sharex=True, sharey=True, squeeze=False)[:, 0]
        fig.subplots_adjust(left=left, right=right, top=1 - top / height, bottom=bottom / height,
                            hspace=gap / ax_h)
    else:
        ax_w = 4.0
        fig = _figure(n * (ax_w + 0.6) + 0.6, ax_w * aspect + 1.2)
        axes = fig.subplots(1, n, sharex=True, sharey=True, squeeze=False)[0]
    for j, (ax, name) in enumerate(zip(axes, names)):
        tr = trajs[name]
        _draw_paths(ax, tr, model, [float(tr.times[-1])], legend=(j == 0))
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
        ax.set_title(name, fontsize=9)
        if wide and j < n - 1:
            ax.set_xlabel("")
    if title:
        fig.suptitle(title, fontsize=10)
    handles, labels = axes[0].get_legend_handles_labels()
    _legend_below(axes[-1], handles, labels)
    return _save(fig, path)
