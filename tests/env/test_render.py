"""Rendering (formation_env.render) and video writing (formation_env.video)."""

from __future__ import annotations

import os
import sys

import imageio.v3 as iio
import numpy as np
import pytest

import formation_env as fe
from baselines.nominal import LQRController
from formation_env.env import WorldState
from formation_env.formation import slot_positions
from formation_env.render import PALETTE, FormationRenderer, import_pygame

W = H = 700


def _renderer(scn="paper_sim", **kw) -> tuple[fe.FormationEnv, FormationRenderer]:
    env = fe.FormationEnv(scn)
    env.reset(seed=0)
    return env, FormationRenderer(env.scenario, env.model, mode="rgb_array", **kw)


def _in_formation(model, q_r: np.ndarray) -> WorldState:
    """Every robot exactly on its slot, heading and speed of the leader."""
    m = model.num_robots
    poses = np.zeros((m, 4))
    poses[:, :2] = slot_positions(q_r[:2], q_r[2], model.offsets)
    poses[:, 2], poses[:, 3] = q_r[2], q_r[3]
    return WorldState(0, 0.0, poses, q_r.copy(), np.zeros((m, 2)))


def _inside(pix: np.ndarray) -> bool:
    return bool(np.all((pix[:, 0] >= 0) & (pix[:, 0] < W) & (pix[:, 1] >= 0) & (pix[:, 1] < H)))


# ---------------------------------------------------------------------- frames
def test_rgb_array_frame_shape_dtype_and_content():
    env = fe.FormationEnv("paper_sim", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert isinstance(frame, np.ndarray) and frame.shape == (H, W, 3) and frame.dtype == np.uint8
    colours, counts = np.unique(frame.reshape(-1, 3), axis=0, return_counts=True)
    assert len(colours) > 50                                   # antialiased shapes, text, grid
    assert counts.max() / counts.sum() > 0.5                   # mostly a plain light background
    assert colours[counts.argmax()].min() > 230
    # The centre of each robot's triangle is filled with its column's palette colour.
    r = env._renderer
    pix = r.world_to_pixel(env.world.poses[:, :2]).round().astype(int)
    for i, (x, y) in enumerate(pix):
        assert tuple(frame[y, x]) == tuple(r.colors[i]), f"robot_{i + 1}"
    env.close()


def test_column_colours_follow_lateral_offsets():
    env, r = _renderer()
    # paper_sim offsets: d_y = +1 for robots 1, 3, 5, 7 and -1 for 2, 4, 6, 8; columns sorted ascending.
    np.testing.assert_array_equal(r.columns, [1, 0, 1, 0, 1, 0, 1, 0])
    assert tuple(r.colors[1]) == PALETTE[0] and tuple(r.colors[0]) == PALETTE[1]
    _, r4 = _renderer(fe.make_scenario(12, columns=4))
    assert len({tuple(c) for c in r4.colors}) == 4
    lat = np.round(r4.model.offsets[:, 1], 9)
    for c in range(4):                                          # one colour per distinct lateral offset
        assert len(set(lat[r4.columns == c])) == 1


def test_obstacle_drawn_when_in_view():
    env, r = _renderer()
    q_r = env.model.reference_states[0].copy()
    q_r[:2] = env.model.constraints.obstacle_centers[0] + (5.0, -1.0)     # leader 5 m past obstacle 0
    world = _in_formation(env.model, q_r)
    world.poses[:, :2] += (0.0, 3.0 - world.poses[:, 1].max())            # keep robots off the obstacle
    frame = r.draw(world, None)
    x, y = r.world_to_pixel(env.model.constraints.obstacle_centers[:1]).round().astype(int)[0]
    assert frame[y, x].max() < 100                                        # dark filled disc
    # The constraint ring: red pixels at radius r_o along the +x axis.
    r_o = env.model.constraints.obstacle_constraint_radii[0] * r.camera[1]
    ring = frame[y, int(round(x + r_o)) - 1: int(round(x + r_o)) + 2].astype(int)
    assert np.any((ring[:, 0] > 150) & (ring[:, 1] < 150))


# ---------------------------------------------------------------------- camera
def test_world_to_pixel_is_a_similarity_with_y_up():
    env, r = _renderer()
    r.draw(env.world, None)
    c, scale = r.camera
    np.testing.assert_allclose(r.world_to_pixel(c[None]), [[W / 2, H / 2]])
    pts = c + np.array([[1.0, 0.0], [0.0, 1.0]])
    np.testing.assert_allclose(r.world_to_pixel(pts), [[W / 2 + scale, H / 2], [W / 2, H / 2 - scale]])
    assert scale <= min(W, H) / 12.0 + 1e-9                    # the window is at least min_window = 12 m
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        r.world_to_pixel(np.zeros(3))


def test_camera_centre_is_mean_of_robots_and_leader_on_first_draw():
    env, r = _renderer()
    w = env.world
    r.draw(w, None)
    expected = np.vstack([w.poses[:, :2], w.reference[None, :2]]).mean(axis=0)
    np.testing.assert_allclose(r.camera[0], expected)


def test_camera_zooms_out_to_fit_a_spread_formation():
    env, r = _renderer(margin=1.5)
    w = env.world
    q = w.poses.copy()
    q[:, 0] = np.linspace(-20.0, 20.0, len(q))                # 40 m wide
    q[:, 1] = 0.0
    # The leader and its slots sit at the centre, so the extent is set by the robots.
    q_r = np.array([0.0, 0.0, 0.0, 1.0])
    world = WorldState(1, 0.05, q, q_r, w.actions)
    r.draw(world, None)
    c, scale = r.camera
    pts = np.vstack([q[:, :2], q_r[None, :2]])
    np.testing.assert_allclose(c, pts.mean(axis=0), atol=1e-12)
    assert scale == pytest.approx((W / 2) / (20.0 + 1.5))      # the outermost robot sits one margin in
    assert _inside(r.world_to_pixel(q[:, :2]))


def test_view_follows_the_formation_under_lqr():
    env = fe.FormationEnv("paper_sim", render_mode="rgb_array")
    obs, _ = env.reset(seed=0)
    ctrl = LQRController.from_env(env)
    ctrl.reset(0)
    f0 = env.render()
    r = env._renderer
    c0 = r.camera[0]
    assert _inside(r.world_to_pixel(env.world.poses[:, :2]))
    for k in range(300):
        obs, *_ = env.step(ctrl.act(obs))
        if k % 10 == 9:
            frame = env.render()
    w = env.world
    c1 = r.camera[0]
    assert w.time == pytest.approx(15.0)
    assert c1[0] - c0[0] > 10.0                                # the leader drove 15 m in +x
    pix = r.world_to_pixel(w.poses[:, :2])
    assert _inside(pix)
    # Smoothed but close: within a metre of the mean of robots and leader.
    target = np.vstack([w.poses[:, :2], w.reference[None, :2]]).mean(axis=0)
    assert np.linalg.norm(c1 - target) < 1.0
    assert frame.shape == f0.shape and np.mean(np.any(frame != f0, axis=2)) > 0.01
    env.close()


# ---------------------------------------------------------------------- overlay numbers
def test_stats_match_closed_form_in_formation():
    env, r = _renderer()
    q_r = np.array([10.0, 1.0, 0.0, 1.0])                    
    world = _in_formation(env.model, q_r)
    st = r.stats(world)
    assert st["rms_slot_error"] == pytest.approx(0.0, abs=1e-12)
    assert st["min_robot_distance"] == pytest.approx(1.0)       # paper_sim rows are 1 m apart
    cons = env.model.constraints
    d = np.hypot(*(world.poses[:, None, :2] - cons.obstacle_centers[None]).transpose(2, 0, 1))
    assert st["min_obstacle_clearance"] == pytest.approx(float((d - cons.obstacle_radii - cons.robot_radius).min()))
    # Shift every robot by (0.3, 0.4): the slot error is 0.5 m for all of them.
    moved = WorldState(0, 0.0, world.poses + np.array([0.3, 0.4, 0.0, 0.0]), q_r, world.actions)
    assert r.stats(moved)["rms_slot_error"] == pytest.approx(0.5)


# ---------------------------------------------------------------------- modes, lifecycle
def test_human_mode_opens_no_window_until_render():
    pygame = import_pygame()
    env = fe.FormationEnv("paper_sim", render_mode="human")
    assert env._renderer is None
    env.reset(seed=0)
    assert env._renderer is None and pygame.display.get_surface() is None
    assert env.render() is None
    assert env._renderer.window_open and pygame.display.get_surface() is not None
    assert pygame.display.get_surface().get_size() == (W, H)
    env.close()
    assert env._renderer is None and pygame.display.get_surface() is None
    env.close()                                                   # idempotent


def test_render_mode_none_returns_none_with_a_warning():
    env = fe.FormationEnv("paper_sim")
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert env.render() is None
    env.close()


def test_close_is_idempotent_and_render_after_close_works():
    env = fe.FormationEnv("paper_sim", render_mode="rgb_array")
    env.reset(seed=0)
    r = env._renderer
    assert r is None
    env.render()
    r = env._renderer
    env.close()
    env.close()
    r.close()
    with pytest.raises(RuntimeError, match="closed"):
        r.draw(env.world, None)
    assert env.render().shape == (H, W, 3)                        # a fresh renderer
    env.close()


def test_renderer_validates_arguments():
    env = fe.FormationEnv("paper_sim")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="mode"):
        FormationRenderer(env.scenario, env.model, mode="ansi")
    with pytest.raises(ValueError, match="width"):
        FormationRenderer(env.scenario, env.model, width=10)
    with pytest.raises(ValueError, match="min_window"):
        FormationRenderer(env.scenario, env.model, min_window=0.0)
    r = FormationRenderer(env.scenario, env.model, width=320, height=200)
    assert r.draw(env.world, None).shape == (200, 320, 3)
    with pytest.raises(ValueError, match="trail"):
        r.draw(env.world, np.zeros((5, 3, 2)))
    bad = WorldState(0, 0.0, np.full((8, 4), np.nan), env.world.reference, env.world.actions)
    with pytest.raises(ValueError, match="finite"):
        r.draw(bad, None)


def test_import_pygame_forces_dummy_audio_when_headless(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setenv("SDL_AUDIODRIVER", "dsp")                  # what pettingzoo sets at import
    import_pygame()
    assert os.environ["SDL_AUDIODRIVER"] == "dummy"
    assert os.environ["SDL_VIDEODRIVER"] in ("dummy", "offscreen")


def test_missing_pygame_names_pygame_ce(monkeypatch):
    monkeypatch.setitem(sys.modules, "pygame", None)              # makes ``import pygame`` fail
    with pytest.raises(ImportError, match="pygame-ce"):
        import_pygame()


# ---------------------------------------------------------------------- video
def _frames(n: int) -> list[np.ndarray]:
    env = fe.FormationEnv("paper_sim", render_mode="rgb_array")
    env.reset(seed=0)
    out = [env.render()]
    zero = {a: np.zeros(2) for a in env.agents}
    for _ in range(n - 1):
        env.step(zero)
        out.append(env.render())
    env.close()
    return out


def test_gif_written_and_readable(tmp_path):
    frames = _frames(6)
    path = fe.save_video(frames, tmp_path / "sub" / "run.gif", fps=10)
    assert path == tmp_path / "sub" / "run.gif" and path.is_file()
    back = iio.imread(path, index=None)
    assert back.shape == (6, H, W, 3)
    assert iio.immeta(path)["duration"] == 100                     # ms per frame at 10 fps
    # Palette quantisation changes few pixels much.
    diff = np.abs(back.astype(int) - np.stack(frames).astype(int)).max(axis=-1)
    assert np.mean(diff > 40) < 0.01


def test_save_video_rejects_bad_input(tmp_path):
    f = np.zeros((32, 48, 3), np.uint8)
    with pytest.raises(ValueError, match="empty"):
        fe.save_video([], tmp_path / "a.gif")
    with pytest.raises(ValueError, match="frame 1 has shape"):
        fe.save_video([f, np.zeros((32, 40, 3), np.uint8)], tmp_path / "a.gif")
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        fe.save_video([np.zeros((32, 48), np.uint8)], tmp_path / "a.gif")
    with pytest.raises(ValueError, match="uint8"):
        fe.save_video([f.astype(float)], tmp_path / "a.gif")
    with pytest.raises(ValueError, match="fps"):
        fe.save_video([f], tmp_path / "a.gif", fps=0)
    with pytest.raises(ValueError, match=".gif"):
        fe.save_video([f], tmp_path / "a.avi")
    assert not list(tmp_path.iterdir())                             # nothing written on error


def test_mp4_is_written_and_reads_back(tmp_path):
    """imageio-ffmpeg is a pinned dependency (it ships its ffmpeg binary in the wheel)."""
    import imageio.v3 as iio

    frames = [np.full((32, 48, 3), 25 * i, np.uint8) for i in range(8)]
    path = fe.save_video(frames, tmp_path / "a.mp4", fps=10)
    back = iio.imread(path)
    assert back.shape == (8, 32, 48, 3)
    assert back[0].mean() < back[-1].mean()                      # the frames kept their order
