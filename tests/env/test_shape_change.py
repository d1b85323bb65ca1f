"""Formation transformation (issue 26 part 4): ``formation.transform`` validation, the shape in force, its blend,
what the env publishes, and a gate passed in single file."""

from __future__ import annotations

import re

import numpy as np
import pytest

import formation_env
from formation_env import clutter, families, make_scenario
from formation_env.metrics import slot_error_vectors
from formation_env.runner import run_episode
from formation_env.scenario import ScenarioError, ShapeChange, column_offsets, from_dict, to_dict

LINE = {"kind": "line", "start": [0.0, 0.0, 0.0], "speed": 1.0}
FILE = {"shape": "single_file", "from_s": 10.0, "to_s": 15.0, "blend": 4.0, "lateral": 0.5}


def _scn(transform, m=6, **kw):
    return make_scenario(m, reference=LINE, duration=kw.pop("duration", 30.0), transform=transform, **kw)


@pytest.mark.parametrize("change, field, words", [
    ({"from_s": 1.0, "to_s": 2.0}, "formation.transform[0].shape", "exactly one of"),
    ({**FILE, "offsets": [[0, 0]] * 6}, "formation.transform[0].shape", "exactly one of"),
    ({**FILE, "shape": "wedge"}, "formation.transform[0].shape", "'single_file'"),
    ({**FILE, "to_s": 5.0}, "formation.transform[0].to_s", ">= from_s"),
    ({**FILE, "from_s": -1.0}, "formation.transform[0].from_s", ">= 0"),
    ({**FILE, "blend": 0.0}, "formation.transform[0].blend", "> 0"),
    ({**FILE, "blend_out": -1.0}, "formation.transform[0].blend_out", "> 0"),
    ({**FILE, "spacing": 0.3}, "formation.transform[0].spacing", "robot_constraint_radius"),
    ({**FILE, "colour": 1}, "formation.transform[0].colour", "unknown key"),
    ({"offsets": [[0.0, 0.0]] * 5, "from_s": 1.0, "to_s": 2.0}, "formation.transform[0].offsets", "6 entries"),
    ({"offsets": [[0.0, float(i > 0)] for i in range(6)], "from_s": 1.0, "to_s": 2.0},
     "formation.transform[0].offsets", "same slot"),
])
def test_bad_changes_are_named(change, field, words):
    with pytest.raises(ScenarioError, match=rf"'{re.escape(field)}'.*{re.escape(words)}"):
        _scn([change])


def test_overlapping_changes_are_refused_and_a_crossfade_is_not():
    first = {**FILE, "from_s": 10.0, "to_s": 15.0, "blend": 4.0}
    with pytest.raises(ScenarioError, match=r"'formation.transform\[1\].from_s'.*overlaps transform\[0\]"):
        _scn([first, {**FILE, "from_s": 16.0, "to_s": 20.0, "blend": 4.0}])
    # blend in over exactly the previous one's blend out: the weights sum to 1, a direct change of shape
    scn = _scn([first, {**FILE, "lateral": -0.5, "from_s": 19.0, "to_s": 22.0, "blend": 4.0}], duration=40.0)
    w = formation_env.FormationEnv(scn).model.shape_weights
    s = formation_env.FormationEnv(scn).model.arc_length
    cross = (s > 15.0) & (s < 19.0)
    assert np.allclose(w[:, cross].sum(axis=0), 1.0)


def test_a_blend_out_of_its_own_length_crossfades_into_the_next_shape():
    # stagger (forward offsets of the file, own lateral ones) blended in over 6 m, out over 2 m into the file
    base = np.array(column_offsets(6, 2.0, 1.0, 2))
    file = ShapeChange(from_s=0.0, to_s=0.0, shape="single_file", lateral=0.5).target_offsets(base)
    stagger = [[float(a), float(b)] for a, b in zip(file[:, 0], base[:, 1])]
    hold = 6.0 + 1e-7 * 3          # arc lengths written as sums: the overlap check allows rounding
    first = {"offsets": stagger, "from_s": hold, "to_s": hold + 1.0, "blend": 6.0, "blend_out": 2.0}
    second = {**FILE, "from_s": hold + 1.0 + 2.0, "to_s": 15.0, "blend": 2.0}
    model = formation_env.FormationEnv(_scn([first, second], duration=40.0)).model
    s, w = model.arc_length, model.shape_weights
    rise = (s > hold - 6.0) & (s < hold)
    assert np.all(np.diff(w[0, rise]) > 0) and 0.0 < w[0, rise].min() and w[0, rise].max() < 1.0
    cross = (s > hold + 1.0) & (s < hold + 3.0)
    assert cross.sum() > 5 and np.allclose(w[:, cross].sum(axis=0), 1.0)
    k = int(np.argmin(np.abs(s - (hold + 0.5))))
    assert np.allclose(model.offsets_at(k), stagger)
    with pytest.raises(ScenarioError, match=r"transform\[1\].from_s.*blend out 2"):
        _scn([first, {**second, "from_s": hold + 2.0, "blend": 1.0}], duration=40.0)


def test_slot_targets_carry_the_slots_own_motion_while_the_shape_changes():
    scn = _scn([FILE], formation_reference="slot", duration=30.0)
    model = formation_env.FormationEnv(scn).model
    k = np.arange(0, model.num_steps - 1)
    slots = model.reference_states[k, None, :2] + model.offsets_table(k)     # straight reference, heading 0
    vel = (model.reference_states[k + 1, None, :2] + model.offsets_table(k + 1) - slots) / model.dt
    targets = model.target_window(0, len(k) - 1)[:len(k)]
    assert np.allclose(targets[..., 1], np.hypot(vel[..., 0], vel[..., 1]), atol=1e-9)
    assert np.allclose(targets[..., 0], np.arctan2(vel[..., 1], vel[..., 0]), atol=1e-9)
    moving = np.abs(model.offsets_table(k + 1) - model.offsets_table(k)).sum(axis=(1, 2)) > 1e-6
    assert moving.any() and np.abs(targets[moving, :, 0]).max() > 0.05      # the slots turn while they move
    assert np.allclose(targets[~moving, :, 1], 1.0)


def test_the_option_round_trips_through_a_file_dict():
    scn = _scn([FILE])
    again = from_dict(to_dict(scn))
    assert again == scn and again.formation.transform[0] == ShapeChange(**FILE)


def test_single_file_keeps_rank_order_and_centre():
    base = np.array(column_offsets(6, 2.0, 1.0, 2))
    file = ShapeChange(**FILE).target_offsets(base)
    assert np.allclose(file[:, 1], 0.5)
    assert np.allclose(file[:, 0], np.mean(base[:, 0]) + np.array([2.5, 1.5, 0.5, -0.5, -1.5, -2.5]))


def test_blend_is_smooth_and_restores_the_shape():
    env = formation_env.FormationEnv(_scn([FILE]))
    mdl = env.model
    s = mdl.arc_length
    table = mdl.offsets_table(np.arange(len(s)))
    base = mdl.offsets
    target = ShapeChange(**FILE).target_offsets(base)
    assert np.array_equal(table[s <= 6.0 - 1e-9], np.broadcast_to(base, table[s <= 6.0 - 1e-9].shape))
    assert np.allclose(table[(s >= 10.0) & (s <= 15.0)], target)
    assert np.allclose(table[s >= 19.0 + 1e-9], base)
    # no step: the largest change per step is the smoothstep's slope (1.5 / blend) times the arc per step
    step = np.abs(np.diff(table, axis=0)).max()
    ds = mdl.dt * 1.0
    assert step <= 1.5 * ds / 4.0 * np.abs(target - base).max() + 1e-12
    assert step > 0
    for k in (0, 150, 240, 400):
        assert np.array_equal(mdl.offsets_at(k), table[k])
    assert np.array_equal(mdl.offsets_window(100, 5), table[100:106])


def test_no_change_publishes_the_formations_offsets():
    env = formation_env.FormationEnv(_scn([]))
    assert not env.model.shape_changes
    _, infos = env.reset(seed=0)
    assert env.model.offsets_at(123) is env.model.offsets
    assert all(np.array_equal(infos[a]["slot_offset"], env.model.offsets[i]) for i, a in enumerate(env.agents))


def _at_slots(scn, k=0):
    """Fixed start exactly on the slots in force at step k of ``scn`` (heading and speed of the leader)."""
    mdl = formation_env.FormationEnv(scn).model
    q_r = mdl.reference(k)
    slots = q_r[:2] + mdl.offsets_at(k)          # heading 0: the leader frame is the world frame
    return scn.replace(initial={"kind": "fixed", "poses": [[x, y, q_r[2], q_r[3]] for x, y in slots]})


def test_a_robot_on_its_transformed_slot_has_no_error():
    scn = _at_slots(_scn([{**FILE, "from_s": 0.0, "to_s": 15.0}]))     # in force from the start
    env = formation_env.FormationEnv(scn)
    obs, infos = env.reset(seed=0)
    assert not np.array_equal(env.model.offsets_at(0), env.model.offsets)
    for i, a in enumerate(env.agents):
        assert infos[a]["formation_error"] == pytest.approx(0.0, abs=1e-12)
        assert np.allclose(infos[a]["error"], 0.0, atol=1e-12)
        assert np.allclose(obs[a][:4], 0.0, atol=1e-12)                 # the observed error too
    rewards = env.step({a: np.zeros(2) for a in env.agents})[1]
    assert all(r == pytest.approx(0.0, abs=1e-12) for r in rewards.values())
    # the same poses against the formation's own shape are off
    plain = formation_env.FormationEnv(scn.replace(formation={"transform": []}))
    _, infos = plain.reset(seed=0)
    assert max(infos[a]["formation_error"] for a in plain.agents) > 1.0


def test_env_publishes_the_slots_in_force_each_step():
    env = formation_env.FormationEnv(_scn([FILE]))
    obs, infos = env.reset(seed=0)
    arrays_env = formation_env.FormationEnv(_scn([FILE]))
    _, arr = arrays_env.reset_arrays(seed=0)
    for k in range(1, 320):
        _, _, _, _, infos = env.step({a: np.zeros(2) for a in env.agents})
        arr = arrays_env.step_arrays(np.zeros((6, 2)))[5]
        want = env.model.offsets_at(k)
        assert np.array_equal(np.stack([infos[a]["slot_offset"] for a in env.agents]), want)
        assert np.array_equal(arr["slot_offset"], want)


def test_metrics_measure_against_the_shape_in_force():
    scn = _at_slots(_scn([{**FILE, "from_s": 0.0, "to_s": 100.0}], duration=5.0))
    ep = run_episode(scn, "lqr", seed=0, steps=40)
    assert np.abs(slot_error_vectors(ep.trajectory, formation_env.FormationEnv(scn).model)).max() < 1e-9
    assert ep.metrics["final_formation_error_m"] < 1e-9 and ep.metrics["robots_far_at_end"] == 0


def test_vector_env_refuses_a_change_of_shape():
    from formation_env.vector_env import FormationVectorEnv
    with pytest.raises(ScenarioError, match="formation.transform"):
        FormationVectorEnv(2, _scn([FILE]))


def _gate_scenario(transform: bool):
    rng = np.random.default_rng(0)
    lay = clutter.build(rng, ["gate"], 8.0, families._lanes(4, 2, 2.0))
    changes = families.gate_transforms(lay.gates, np.array(column_offsets(4, 2.0, 1.0, 2))) if transform else []
    scn = make_scenario(4, name="gate4", obstacles=lay.obstacles, duration=30.0, transform=changes,
                        reference={"kind": "line", "start": [0.0, 0.0, 0.0], "speed": 0.8})
    return scn, lay.gates[0]


def test_a_tracking_controller_follows_the_single_file_through_a_gate():
    # LQR tracks its slot and nothing else: through a 0.75 m gate it collides in two columns and passes
    # untouched in single file
    scn, (x, g, width) = _gate_scenario(True)
    assert width < clutter.TWO_ROBOT_GAP_M
    ep = run_episode(scn, "lqr", seed=0, random_start=True)
    assert ep.metrics["collisions"] == 0 and ep.metrics["constraint_violations"] == 0
    assert ep.metrics["success"] and ep.metrics["robots_far_at_end"] == 0
    px, py = ep.trajectory.poses[..., 0], ep.trajectory.poses[..., 1]
    for i in range(4):
        k = int(np.argmax(px[:, i] > x))
        assert k > 0 and abs(py[k, i] - g) < (width - clutter.ONE_ROBOT_GAP_M) / 2
    rigid = run_episode(_gate_scenario(False)[0], "lqr", seed=0, random_start=True)
    assert rigid.metrics["collisions"] > 0


def test_a_scenario_file_takes_changes_of_shape(tmp_path):
    text = (formation_env.scenario.SCENARIO_DIR / "paper_real.toml").read_text()
    text = text.replace("[reference]", "[[formation.transform]]\nshape = \"single_file\"\nfrom_s = 3.0\nto_s = 4.0\n"
                                       "blend = 1.5\n\n[reference]")
    path = tmp_path / "file.toml"
    path.write_text(text)
    scn = formation_env.load_scenario(path)
    assert scn.formation.transform == (ShapeChange(from_s=3.0, to_s=4.0, shape="single_file", blend=1.5),)
    path.write_text(text.replace("to_s = 4.0", "to_s = 1.0"))
    with pytest.raises(ScenarioError, match=re.escape("'formation.transform[0].to_s': must be >= from_s = 3")):
        formation_env.load_scenario(path)


def test_a_random_start_is_drawn_around_the_slots_in_force():
    scn = _scn([{**FILE, "from_s": 2.0, "to_s": 15.0, "blend": 4.0}])      # half blended at the start
    env = formation_env.FormationEnv(scn)
    start = scn.formation.start_offsets()
    assert np.allclose(start, env.model.offsets_at(0))
    assert 0.0 < env.model.shape_weights[0, 0] < 1.0
    q_r = env.model.reference(0)
    ic = scn.initial
    for seed in range(5):
        env.reset_arrays(seed=seed)
        rel = env.world.poses[:, :2] - q_r[:2] - start            # heading 0: leader frame = world frame
        assert (np.abs(rel[:, 0] - ic.lag) <= ic.lag_spread + 1e-12).all()
        assert (np.abs(rel[:, 1]) <= ic.lateral_spread + 1e-12).all()


def test_the_renderer_draws_and_measures_the_slots_in_force():
    from formation_env.render import FormationRenderer
    scn = _at_slots(_scn([{**FILE, "from_s": 0.0, "to_s": 15.0}]))
    env = formation_env.FormationEnv(scn, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.ndim == 3 and frame.dtype == np.uint8
    renderer = FormationRenderer(scn, env.model)
    assert renderer.stats(env.world)["rms_slot_error"] == pytest.approx(0.0, abs=1e-12)
    rigid = FormationRenderer(scn.replace(formation={"transform": []}),
                              formation_env.FormationEnv(scn.replace(formation={"transform": []})).model)
    assert rigid.stats(env.world)["rms_slot_error"] > 1.0
    env.close()
    renderer.close()
    rigid.close()


def test_the_plots_show_the_slots_in_force(tmp_path):
    from formation_env.plotting import default_snapshot_times, plot_errors, plot_trajectories
    scn, _ = _gate_scenario(True)
    ep = run_episode(scn, "lqr", seed=0, random_start=True, steps=300)
    mdl = formation_env.FormationEnv(scn).model
    k_full = int(np.argmax(mdl.shape_weights[0] >= 1.0))
    assert any(abs(t - k_full * scn.dt) < 1e-9 for t in default_snapshot_times(ep.trajectory, mdl))
    assert plot_trajectories(ep.trajectory, mdl, tmp_path / "t.png").stat().st_size > 0
    assert plot_errors(ep.trajectory, mdl, tmp_path / "e.png").stat().st_size > 0
