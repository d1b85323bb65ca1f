"""pygame rendering of the formation: robots, graph, obstacles, trails, slots and a following camera.

The env builds a :class:`FormationRenderer` lazily inside ``render()`` (never at construction), so
PettingZoo's ``render_test`` (which constructs with ``render_mode="human"`` first) opens no window.
pygame (the ``pygame-ce`` distribution) is imported only when a renderer is built.

World frame: x right, y up [m]. Pixel frame: column right, row down [px]. Everything that can be is
vectorised with numpy; the remaining Python loops are over pygame draw calls (one per robot, edge or
obstacle), which pygame cannot batch.
"""

from __future__ import annotations

import math
import os
from typing import TYPE_CHECKING

import numpy as np

from .formation import slot_positions

if TYPE_CHECKING:  # pragma: no cover
    from .env import WorldState
    from .model import FormationModel
    from .scenario import Scenario

__all__ = ["FormationRenderer", "PALETTE", "import_pygame"]

# Colour-blind-friendly palette (Okabe-Ito order), one colour per formation column, cycled beyond 8.
PALETTE: tuple[tuple[int, int, int], ...] = (
    (0, 114, 178), (230, 159, 0), (0, 158, 115), (204, 121, 167),
    (86, 180, 233), (213, 94, 0), (120, 94, 180), (140, 110, 40),
)
_BACKGROUND = (250, 250, 247)
_GRID_MINOR = (234, 234, 230)
_GRID_MAJOR = (214, 214, 208)
_PATH = (170, 170, 170)
_EDGE = (120, 120, 130)
_PIN = (200, 150, 40)
_OBSTACLE = (70, 74, 84)
_OBSTACLE_RING = (215, 60, 50)
_ACTIVATION_RING = (240, 190, 180)
_LEADER = (25, 25, 25)
_TEXT = (30, 30, 30)
_WARN = (200, 40, 30)
_CROWD_KEY = (255, 0, 255)      # transparent colour of the crowd layer (never a shading colour)


def import_pygame():
    """Import pygame, headless when no display exists.

    Without ``DISPLAY`` / ``WAYLAND_DISPLAY`` SDL would fail to open its video and audio devices, so the
    dummy drivers are selected first. The audio driver is forced (PettingZoo sets ``dsp`` at import,
    which does not exist on most machines); an explicit ``SDL_VIDEODRIVER`` (e.g. ``offscreen``) is kept.
    SDL reads these variables when a subsystem is initialised, so this also works if pygame was imported
    earlier.

    Returns:
        The ``pygame`` module.

    Raises:
        ImportError: pygame is not installed (the message names the ``pygame-ce`` package).
    """
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
        os.environ["SDL_AUDIODRIVER"] = "dummy"
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    try:
        import pygame
        import pygame.gfxdraw  # noqa: F401  (a submodule; not imported by ``import pygame``)
    except ImportError as exc:
        raise ImportError("rendering formation_env needs pygame: pip install pygame-ce") from exc
    return pygame


def _nice_step(span: float, target: int) -> float:
    """The largest 1/2/5 x 10^n step giving at least ``target`` intervals over ``span``."""
    raw = span / max(target, 1)
    mag = 10.0 ** math.floor(math.log10(raw))
    for f in (5.0, 2.0, 1.0):
        if f * mag <= raw:
            return f * mag
    return mag


class FormationRenderer:
    """Draws :class:`~formation_env.env.WorldState` snapshots of one scenario.

    Args:
        scenario: the running scenario (name, robot radius).
        model: its published model (offsets, graph, constraints, leader plan).
        mode: ``"rgb_array"`` (draw off-screen, :meth:`draw` returns the frame) or ``"human"`` (draw to a
            window opened on the first :meth:`draw`; returns None).
        width, height: frame size [px].
        min_window: smallest world extent shown along the shorter frame side [m]; keeps the zoom stable
            when the formation is tight.
        margin: world margin kept around robots, slots and leader [m].
        follow_tau: time constant of the camera centre's low-pass filter [s] (0: no smoothing). The filter
            runs on world time, so rendering every k-th step smooths the same as rendering every step.
        zoom_tau: time constant for zooming back in [s]; zooming out is immediate so nothing leaves view.
        fps: frame rate the human window is paced at (default: 1 / dt).
        legend: draw the key in the bottom-right corner.
        crowd_threshold: above this many robots the zoomed-out crowd view is drawn: robots as a density
            shading (robots per cell of ``crowd_cell`` px, log-scaled), robots closer than r_c to another in
            red, no per-robot trails, slots, labels, links or pinning lines (thousands of them would hide
            everything and cost a draw call each).
        crowd_cell: cell size of the density shading [px].

    Attributes:
        columns: (M,) formation column of each robot (index of its distinct lateral offset ``d_i,y``,
            ascending). colors: (M, 3) its palette colour.
    """

    def __init__(self, scenario: Scenario, model: FormationModel, mode: str = "rgb_array", *, width: int = 700,
                 height: int = 700, min_window: float = 12.0, margin: float = 1.5, follow_tau: float = 0.5,
                 zoom_tau: float = 2.0, fps: int | None = None, legend: bool = True,
                 crowd_threshold: int = 256, crowd_cell: int = 3) -> None:
        if mode not in ("rgb_array", "human"):
            raise ValueError(f"mode must be 'rgb_array' or 'human', got {mode!r}")
        for name, val in (("width", width), ("height", height)):
            if not isinstance(val, (int, np.integer)) or val < 64:
                raise ValueError(f"{name} must be an int >= 64 [px], got {val!r}")
        for name, val in (("min_window", min_window), ("margin", margin), ("follow_tau", follow_tau),
                          ("zoom_tau", zoom_tau)):
            if not (np.isfinite(val) and val >= 0) or (name == "min_window" and val <= 0):
                raise ValueError(f"{name} must be a finite {'positive' if name == 'min_window' else 'non-negative'}"
                                 f" number, got {val!r}")
        for name, val, lo in (("crowd_threshold", crowd_threshold, 0), ("crowd_cell", crowd_cell, 1)):
            if isinstance(val, (bool, np.bool_)) or not isinstance(val, (int, np.integer)) or val < lo:
                raise ValueError(f"{name} must be an int >= {lo}, got {val!r}")
        self.pg = import_pygame()
        pg = self.pg
        self.crowd = model.num_robots > crowd_threshold
        self.crowd_cell = int(crowd_cell)
        self.scenario = scenario
        self.model = model
        self.mode = mode
        self.width, self.height = int(width), int(height)
        self.min_window = float(min_window)
        self.margin = float(margin)
        self.follow_tau = float(follow_tau)
        self.zoom_tau = float(zoom_tau)
        self.fps = int(fps) if fps is not None else max(1, int(round(1.0 / model.dt)))

        _, cols = np.unique(np.round(model.offsets[:, 1], 9), return_inverse=True)
        self.columns = cols.reshape(-1)
        self.colors = np.array([PALETTE[c % len(PALETTE)] for c in self.columns], dtype=int)
        self._dark = (self.colors * 0.55).astype(int)
        self._light = (self.colors + (255 - self.colors) * 0.55).astype(int)
        self._trail_color = (self.colors + (255 - self.colors) * 0.35).astype(int)

        # Off-screen canvas: rgb_array never touches the display subsystem.
        self._surf = pg.Surface((self.width, self.height))
        self._window = None
        self._clock = None
        if not pg.font.get_init():
            pg.font.init()
        self._font = pg.font.Font(None, 22)
        self._font_small = pg.font.Font(None, 16)
        self._labels = [] if self.crowd else [
            self._font_small.render(str(i + 1), True, tuple(int(c) for c in self._dark[i]))
            for i in range(model.num_robots)]
        # one more row for the change of shape in force (formation.transform)
        self._panel = pg.Surface((286, 123 if model.shape_changes else 100), pg.SRCALPHA)
        self._legend = self._make_legend() if legend else None
        self._last_time: float | None = None
        q_r = model.reference(0)
        self._center = np.mean(np.vstack([slot_positions(q_r[:2], q_r[2], model.offsets), q_r[None, :2]]), 0)
        self._scale = min(self.width, self.height) / self.min_window      # px per m
        self._closed = False

    # ------------------------------------------------------------------ camera
    @property
    def camera(self) -> tuple[np.ndarray, float]:
        """Current view: centre (2,) [m] and scale [px/m]."""
        return self._center.copy(), self._scale

    def world_to_pixel(self, points: np.ndarray) -> np.ndarray:
        """Map world points to pixel coordinates with the current camera (the one of the last draw).

        Args:
            points: (N, 2) world positions [m].

        Returns:
            (N, 2) float pixel coordinates (column, row) [px]; inside the frame iff 0 <= col < width and
            0 <= row < height.
        """
        p = np.asarray(points, dtype=float)
        if p.ndim != 2 or p.shape[1] != 2:
            raise ValueError(f"points must have shape (N, 2), got {p.shape}")
        out = np.empty_like(p)
        out[:, 0] = 0.5 * self.width + (p[:, 0] - self._center[0]) * self._scale
        out[:, 1] = 0.5 * self.height - (p[:, 1] - self._center[1]) * self._scale
        return out

    def _update_camera(self, target: np.ndarray, pts: np.ndarray, time: float) -> None:
        """Low-pass the centre towards ``target`` (2,); pick the zoom so all ``pts`` (N, 2) fit."""
        restart = self._last_time is None or time <= self._last_time
        dt = 0.0 if restart else time - self._last_time
        a_c = 1.0 if restart or self.follow_tau == 0 else 1.0 - math.exp(-dt / self.follow_tau)
        self._center = self._center + a_c * (target - self._center)
        # Largest scale that keeps every point plus the margin inside, at the (smoothed) centre.
        ext = np.maximum(np.abs(pts - self._center).max(axis=0) + self.margin, 1e-9)
        fit = min(0.5 * self.width / ext[0], 0.5 * self.height / ext[1],
                  min(self.width, self.height) / self.min_window)
        if restart or fit < self._scale:
            self._scale = fit
        else:
            a_z = 1.0 if self.zoom_tau == 0 else 1.0 - math.exp(-dt / self.zoom_tau)
            self._scale += a_z * (fit - self._scale)
        self._last_time = time

    # ------------------------------------------------------------------ drawing
    def draw(self, world: WorldState, trail: np.ndarray | None = None) -> np.ndarray | None:
        """Draw one snapshot.

        Args:
            world: the true world (poses (M, 4), leader state (4,), time [s]).
            trail: (T, M, 2) past positions [m] (oldest first), or None / empty for no trails.

        Returns:
            (height, width, 3) uint8 RGB frame in ``rgb_array`` mode, None in ``human`` mode.
        """
        if self._closed:
            raise RuntimeError("draw() called on a closed FormationRenderer")
        pg = self.pg
        model = self.model
        m = model.num_robots
        q = np.asarray(world.poses, dtype=float)
        q_r = np.asarray(world.reference, dtype=float)
        if q.shape != (m, 4):
            raise ValueError(f"world.poses must have shape ({m}, 4), got {q.shape}")
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(q_r))):
            raise ValueError("world.poses and world.reference must be finite to be drawn")
        if trail is not None:
            trail = np.asarray(trail, dtype=float)
            if trail.size == 0:
                trail = None
            elif trail.ndim != 3 or trail.shape[1:] != (m, 2):
                raise ValueError(f"trail must have shape (T, {m}, 2), got {trail.shape}")
        slots = slot_positions(q_r[:2], q_r[2], model.offsets_at(world.step))     # the slots in force
        robots_leader = np.vstack([q[:, :2], q_r[None, :2]])
        self._update_camera(robots_leader.mean(axis=0), np.vstack([robots_leader, slots]), float(world.time))

        s = self._surf
        s.fill(_BACKGROUND)
        self._draw_grid(s)
        self._draw_path(s)
        self._draw_obstacles(s)
        if self.crowd:
            self._draw_crowd(s, q)
            self._draw_leader(s, q_r)
            self._draw_overlay(s, world)
        elif trail is not None and len(trail) > 1:
            pix = self.world_to_pixel(trail.reshape(-1, 2)).reshape(trail.shape)
            for i in range(m):
                pg.draw.lines(s, self._trail_color[i], False, pix[:, i].tolist(), 2)
        if not self.crowd:
            self._draw_slots(s, q, slots)
            self._draw_graph(s, q, q_r)
            self._draw_leader(s, q_r)
            self._draw_robots(s, q)
            self._draw_overlay(s, world)

        self._pairs_cache = None
        if self.mode == "human":
            self._show()
            return None
        # tobytes emits rows in (H, W, 3) order: 4x faster than transposing surfarray's (W, H, 3) view.
        return np.frombuffer(pg.image.tobytes(s, "RGB"), np.uint8).reshape(self.height, self.width, 3).copy()

    def _draw_grid(self, s) -> None:
        pg = self.pg
        w_m = self.width / self._scale
        minor = _nice_step(w_m, 12)
        major = minor * 5
        lo = self._center - 0.5 * np.array([self.width, self.height]) / self._scale
        hi = self._center + 0.5 * np.array([self.width, self.height]) / self._scale
        for step, color in ((minor, _GRID_MINOR), (major, _GRID_MAJOR)):
            xs = np.arange(math.ceil(lo[0] / step), math.floor(hi[0] / step) + 1) * step
            ys = np.arange(math.ceil(lo[1] / step), math.floor(hi[1] / step) + 1) * step
            cols = 0.5 * self.width + (xs - self._center[0]) * self._scale
            rows = 0.5 * self.height - (ys - self._center[1]) * self._scale
            for c in cols.round().astype(int).tolist():
                pg.draw.line(s, color, (c, 0), (c, self.height))
            for r in rows.round().astype(int).tolist():
                pg.draw.line(s, color, (0, r), (self.width, r))

    def _draw_path(self, s) -> None:
        # The leader's whole plan, clipped to what is in view (plus a band) so pygame gets few points.
        ref = self.model.reference_states[:, :2]
        half = 0.5 * np.array([self.width, self.height]) / self._scale + 1.0
        vis = np.all(np.abs(ref - self._center) <= half, axis=1)
        if vis.sum() > 1:
            idx = np.flatnonzero(vis)
            pts = self.world_to_pixel(ref[idx[0]:idx[-1] + 1])
            self.pg.draw.aalines(s, _PATH, False, pts.tolist())

    def _draw_obstacles(self, s) -> None:
        cons = self.model.constraints
        if not cons.num_obstacles:
            return
        gfx = self.pg.gfxdraw
        pix = self.world_to_pixel(cons.obstacle_centers).round().astype(int).tolist()
        r_phys = np.maximum(2, np.round(cons.obstacle_radii * self._scale)).astype(int).tolist()
        r_con = np.round(cons.obstacle_constraint_radii * self._scale).astype(int).tolist()
        r_act = np.round(cons.obstacle_activation_radii * self._scale).astype(int).tolist()
        for (x, y), rp, rc, ra in zip(pix, r_phys, r_con, r_act):
            if not (-ra <= x <= self.width + ra and -ra <= y <= self.height + ra) or max(rp, rc, ra) > 30000:
                continue                               # off-screen (gfxdraw takes 16-bit coordinates)
            gfx.aacircle(s, x, y, ra, _ACTIVATION_RING)
            gfx.filled_circle(s, x, y, rp, _OBSTACLE)
            gfx.aacircle(s, x, y, rp, _OBSTACLE)
            gfx.aacircle(s, x, y, rc, _OBSTACLE_RING)
            gfx.aacircle(s, x, y, rc + 1, _OBSTACLE_RING)

    def _draw_slots(self, s, q: np.ndarray, slots: np.ndarray) -> None:
        pg = self.pg
        sp = self.world_to_pixel(slots)
        rp = self.world_to_pixel(q[:, :2])
        h = max(3.0, 0.6 * self.scenario.safety.robot_radius * self._scale)
        for i in range(len(slots)):
            x, y = sp[i]
            pg.draw.aaline(s, _GRID_MAJOR, rp[i], sp[i])       # slot error
            pg.draw.line(s, self.colors[i], (x - h, y - h), (x + h, y + h), 2)
            pg.draw.line(s, self.colors[i], (x - h, y + h), (x + h, y - h), 2)

    def _draw_graph(self, s, q: np.ndarray, q_r: np.ndarray) -> None:
        pg = self.pg
        g = self.model.graph
        p = self.world_to_pixel(q[:, :2])
        r_px = self.scenario.safety.robot_radius * self._scale
        if g.num_edges:
            # Arrows j -> i (the direction information flows), trimmed to the robots' discs.
            a, b = p[g.edge_src], p[g.edge_dst]
            d = b - a
            n = np.hypot(d[:, 0], d[:, 1])
            ok = n > 2.5 * r_px + 1.0
            u = d / np.maximum(n, 1e-9)[:, None]
            a2 = a + u * (r_px + 2.0)
            b2 = b - u * (r_px + 3.0)
            head = min(9.0, max(5.0, 0.8 * r_px))
            perp = np.stack((-u[:, 1], u[:, 0]), -1)
            left = b2 - head * u + 0.45 * head * perp
            right = b2 - head * u - 0.45 * head * perp
            for e in np.flatnonzero(ok).tolist():
                pg.draw.aaline(s, _EDGE, a2[e], b2[e])
                pg.draw.polygon(s, _EDGE, (b2[e], left[e], right[e]))
        pinned = np.flatnonzero(g.pinning > 0)
        if len(pinned):
            lr = self.world_to_pixel(q_r[None, :2])[0]
            for i in pinned.tolist():
                self._dashed(s, _PIN, lr, p[i], 6.0, 5.0)

    def _dashed(self, s, color, a: np.ndarray, b: np.ndarray, dash: float, gap: float) -> None:
        d = b - a
        n = float(np.hypot(*d))
        if n < 1.0:
            return
        t0 = np.arange(0.0, n, dash + gap) / n
        t1 = np.minimum(t0 + dash / n, 1.0)
        p0 = a + t0[:, None] * d
        p1 = a + t1[:, None] * d
        for x0, x1 in zip(p0.tolist(), p1.tolist()):
            self.pg.draw.line(s, color, x0, x1, 2)

    def _draw_leader(self, s, q_r: np.ndarray) -> None:
        # A diamond with a heading tick: distinct from the robots' triangles.
        pg = self.pg
        c = self.world_to_pixel(q_r[None, :2])[0]
        r = max(6.0, 1.2 * self.scenario.safety.robot_radius * self._scale)
        h = np.array([math.cos(q_r[2]), -math.sin(q_r[2])])      # pixel rows grow downwards
        n = np.array([-h[1], h[0]])
        pts = [c + r * h, c + 0.6 * r * n, c - r * h, c - 0.6 * r * n]
        pg.draw.polygon(s, (255, 255, 255), pts)
        pg.draw.polygon(s, _LEADER, pts, 2)
        pg.draw.line(s, _LEADER, c + r * h, c + 1.8 * r * h, 2)

    def _draw_robots(self, s, q: np.ndarray) -> None:
        pg = self.pg
        gfx = pg.gfxdraw
        m = len(q)
        c = self.world_to_pixel(q[:, :2])
        r = max(5.0, self.scenario.safety.robot_radius * self._scale)
        th = q[:, 2]
        # Nose on the disc's rim, rear corners at +-140 deg: the triangle is inscribed in the robot disc.
        ang = np.stack((th, th + np.deg2rad(140.0), th - np.deg2rad(140.0)), -1)       # (M, 3)
        tri = np.stack((c[:, None, 0] + r * np.cos(ang), c[:, None, 1] - r * np.sin(ang)), -1)   # (M, 3, 2)
        tri_i = tri.round().astype(int)
        ci = c.round().astype(int)
        ri = int(round(r))
        lab_off = r + 3.0
        for i in range(m):
            x, y = ci[i].tolist()
            if not (-ri <= x <= self.width + ri and -ri <= y <= self.height + ri):
                continue
            pts = tri_i[i].tolist()
            gfx.aacircle(s, x, y, ri, tuple(self._light[i]))
            gfx.filled_polygon(s, pts, tuple(self.colors[i]))
            gfx.aapolygon(s, pts, tuple(self._dark[i]))
            s.blit(self._labels[i], (x + lab_off, y - lab_off - 6))

    def _close_pairs(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pairs (P, 2) of robots within the sensing radius and their distances (P,), from one KD-tree per
        drawn frame (the crowd shading and the overlay share them)."""
        cached = getattr(self, "_pairs_cache", None)
        if cached is not None and cached[0] is q:
            return cached[1]
        from scipy.spatial import cKDTree
        pairs = cKDTree(q[:, :2]).query_pairs(self.model.constraints.sensing_radius, output_type="ndarray")
        rel = q[pairs[:, 0], :2] - q[pairs[:, 1], :2]
        out = (pairs, np.hypot(rel[:, 0], rel[:, 1]))
        self._pairs_cache = (q, out)
        return out

    def _min_robot_distance(self, q: np.ndarray) -> float:
        if len(q) < 2:
            return math.inf
        if len(q) > 64:
            _, d = self._close_pairs(q)
            if len(d):                 # the nearest pair is within the sensing radius: it is among these
                return float(d.min())
        return float(self.model.constraints.nearest_robot_distance(q[:, :2]).min())

    def _draw_crowd(self, s, q: np.ndarray) -> None:
        """Robots as a density shading: one keyed image blit, O(M) numpy, no draw call per robot. Cells with
        robots closer than r_c to another are drawn red, so a conflict is never hidden."""
        pg = self.pg
        cell = self.crowd_cell
        wc, hc = -(-self.width // cell), -(-self.height // cell)
        pix = self.world_to_pixel(q[:, :2])
        cx, cy = np.floor(pix[:, 0] / cell), np.floor(pix[:, 1] / cell)
        inside = (cx >= 0) & (cx < wc) & (cy >= 0) & (cy < hc)
        flat = (cy[inside] * wc + cx[inside]).astype(np.intp)
        counts = np.bincount(flat, minlength=wc * hc)
        full = np.flatnonzero(counts)
        if not len(full):
            return
        level = np.log1p(counts[full]) / math.log1p(int(counts[full].max()))
        base = np.asarray(PALETTE[0], dtype=float)
        # from a light tint of the palette colour (one robot) to the full colour (the densest cell)
        color = 255.0 - (255.0 - base) * (0.4 + 0.6 * level[:, None])
        if len(q) > 1:
            pairs, d = self._close_pairs(q)
            close = pairs[d < self.model.constraints.robot_constraint_radius].ravel()
            if len(close):
                hot = np.zeros(len(q), dtype=bool)
                hot[close] = True
                hot_cells = np.unique(flat[hot[inside]])
                color[np.searchsorted(full, hot_cells)] = _WARN
        # a (cells) image with a colour key where no robot is, scaled up and blitted: SDL's keyed blit does
        # the compositing (no per-pixel alpha, no per-robot draw call)
        img = np.empty((hc * wc, 3), dtype=np.uint8)
        img[:] = _CROWD_KEY
        img[full] = color.astype(np.uint8)
        layer = pg.image.frombuffer(img.tobytes(), (wc, hc), "RGB")
        if cell > 1:
            layer = pg.transform.scale(layer, (wc * cell, hc * cell))
        layer.set_colorkey(_CROWD_KEY)
        s.blit(layer, (0, 0))

    def stats(self, world: WorldState) -> dict[str, float]:
        """The numbers of the text overlay.

        Returns:
            ``time`` [s]; ``rms_slot_error`` = sqrt(mean_i ||delta_i||^2) [m]; ``min_robot_distance``
            (centre to centre, inf when M = 1) [m]; ``min_obstacle_clearance`` (gap between robot disc
            and obstacle disc, negative when they overlap, inf without obstacles) [m].
        """
        q = np.asarray(world.poses, dtype=float)
        cons = self.model.constraints
        delta = self.model.slot_errors(q, np.asarray(world.reference, dtype=float), k=world.step)
        rms = float(np.sqrt(np.mean(np.sum(delta * delta, axis=1))))
        d_rob = self._min_robot_distance(q)
        if cons.num_obstacles:
            clear = float((cons.obstacle_distances(q[:, :2]) - cons.obstacle_radii - cons.robot_radius).min())
        else:
            clear = math.inf
        return {"time": float(world.time), "rms_slot_error": rms, "min_robot_distance": d_rob,
                "min_obstacle_clearance": clear}

    def _draw_overlay(self, s, world: WorldState) -> None:
        pg = self.pg
        cons = self.model.constraints
        st = self.stats(world)
        rms, d_rob, clear = st["rms_slot_error"], st["min_robot_distance"], st["min_obstacle_clearance"]
        rows = [
            (f"{self.scenario.name}", f"t = {world.time:6.2f} s", _TEXT),
            ("RMS slot error", f"{rms:.3f} m", _TEXT),
            ("min robot distance", "-" if math.isinf(d_rob) else f"{d_rob:.3f} m",
             _WARN if d_rob < cons.robot_constraint_radius else _TEXT),
            ("min obstacle clearance", "-" if math.isinf(clear) else f"{clear:.3f} m",
             _WARN if clear < self.scenario.safety.obstacle_margin else _TEXT),
        ]
        if self.model.shape_changes:
            w = self.model.shape_weights[:, min(world.step, self.model.shape_weights.shape[1] - 1)]
            rows.append(("change of shape", f"{100 * float(w.max()):.0f} %" if w.any() else "-", _TEXT))
        panel = self._panel
        panel.fill((255, 255, 255, 215))
        pg.draw.rect(panel, (190, 190, 190, 255), panel.get_rect(), 1)
        pw = panel.get_width()
        for k, (label, value, color) in enumerate(rows):
            y = 8 + 23 * k
            font = self._font
            panel.blit(font.render(label, True, _TEXT), (8, y))
            v = font.render(value, True, color)
            panel.blit(v, (pw - 8 - v.get_width(), y))
        s.blit(panel, (8, 8))
        if self._legend is not None:
            lw, lh = self._legend.get_size()
            s.blit(self._legend, (self.width - lw - 8, self.height - lh - 8))
        self._draw_scale_bar(s)

    def _make_legend(self):
        """The static key (drawn once): robot, slot, leader, link, pinning, obstacle and its radii."""
        pg = self.pg
        items = (["robots (density)", "closer than r_c", "leader", "obstacle", "r_o / activation"] if self.crowd
                 else ["robot", "slot", "leader", "link j -> i", "pinned", "obstacle", "r_o / activation"])
        font = self._font_small
        row, w = 17, 34 + max(font.size(x)[0] for x in items) + 8
        surf = pg.Surface((w, 8 + row * len(items)), pg.SRCALPHA)
        surf.fill((255, 255, 255, 215))
        pg.draw.rect(surf, (190, 190, 190, 255), surf.get_rect(), 1)
        c0 = tuple(int(v) for v in self.colors[0])
        for k, label in enumerate(items):
            y = 4 + row * k + row // 2
            x = 18
            if label == "robot":
                pg.draw.polygon(surf, c0, [(x + 7, y), (x - 5, y - 5), (x - 5, y + 5)])
            elif label == "robots (density)":
                for dx, shade in ((-6, 0.35), (0, 0.7), (6, 1.0)):
                    col = tuple(int(255 - (255 - v) * shade) for v in PALETTE[0])
                    pg.draw.rect(surf, col, (x + dx - 3, y - 3, 6, 6))
            elif label == "closer than r_c":
                pg.draw.rect(surf, _WARN, (x - 3, y - 3, 6, 6))
            elif label == "slot":
                pg.draw.line(surf, c0, (x - 4, y - 4), (x + 4, y + 4), 2)
                pg.draw.line(surf, c0, (x - 4, y + 4), (x + 4, y - 4), 2)
            elif label == "leader":
                pts = [(x + 7, y), (x, y - 4), (x - 7, y), (x, y + 4)]
                pg.draw.polygon(surf, (255, 255, 255), pts)
                pg.draw.polygon(surf, _LEADER, pts, 2)
            elif label.startswith("link"):
                pg.draw.aaline(surf, _EDGE, (x - 9, y), (x + 5, y))
                pg.draw.polygon(surf, _EDGE, [(x + 9, y), (x + 3, y - 3), (x + 3, y + 3)])
            elif label == "pinned":
                pg.draw.line(surf, _PIN, (x - 9, y), (x - 3, y), 2)
                pg.draw.line(surf, _PIN, (x + 2, y), (x + 8, y), 2)
            elif label == "obstacle":
                pg.gfxdraw.filled_circle(surf, x, y, 5, _OBSTACLE)
                pg.gfxdraw.aacircle(surf, x, y, 5, _OBSTACLE)
            else:
                pg.gfxdraw.aacircle(surf, x, y, 6, _OBSTACLE_RING)
                pg.gfxdraw.aacircle(surf, x, y, 8, _ACTIVATION_RING)
            txt = font.render(label, True, _TEXT)
            surf.blit(txt, (34, y - txt.get_height() // 2))
        return surf

    def _draw_scale_bar(self, s) -> None:
        pg = self.pg
        length_m = _nice_step(120.0 / self._scale, 1)
        length_px = int(round(length_m * self._scale))
        x0, y0 = 14, self.height - 16
        pg.draw.line(s, _TEXT, (x0, y0), (x0 + length_px, y0), 2)
        pg.draw.line(s, _TEXT, (x0, y0 - 5), (x0, y0 + 1), 2)
        pg.draw.line(s, _TEXT, (x0 + length_px, y0 - 5), (x0 + length_px, y0 + 1), 2)
        txt = self._font_small.render(f"{length_m:g} m", True, _TEXT)
        s.blit(txt, (x0 + length_px + 6, y0 - txt.get_height() + 3))

    # ------------------------------------------------------------------ window
    def _show(self) -> None:
        pg = self.pg
        if self._window is None:
            pg.display.init()
            self._window = pg.display.set_mode((self.width, self.height))
            pg.display.set_caption(f"formation_env: {self.scenario.name}")
            self._clock = pg.time.Clock()
        pg.event.pump()                                  # keep the window responsive
        self._window.blit(self._surf, (0, 0))
        pg.display.flip()
        self._clock.tick(self.fps)

    @property
    def window_open(self) -> bool:
        """Whether a human-mode window exists."""
        return self._window is not None

    def close(self) -> None:
        """Close the window if one was opened. Idempotent.

        Only the display subsystem is shut down (not ``pygame.quit()``), so other renderers in the same
        process keep their fonts.
        """
        if self._window is not None:
            self.pg.display.quit()
            self._window = None
        self._closed = True
