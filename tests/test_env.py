"""Tests of robot.xml, env.py, terrain.py, stair_aids.py and config.py against hand-worked numbers."""

import math

import mujoco
import numpy as np
import pytest

import config as C
import env as E
import robot as R
import stair_aids as SA
import terrain as TR


def make_env(n=8, seed=0, overrides=(), lanes=None):
    cfg = C.load_config(None, overrides)["env"]
    if lanes is not None:
        cfg["terrain"]["stairs"]["lanes"] = lanes
    return E.WheelLeggedEnv(cfg, n, seed=seed)


FLAT = ("env.terrain.mode=flat",)
LANE = dict(tread=0.32, riser=0.16, num_steps=10, riser_noise=0.0, tread_noise=0.0, lip=0.0)
HOP_REF = ("env.rewards.hop_ref_zones=[0.2,0.1,0.04]", "env.rewards.hop_ref_knee=[1.6,0.6,2.2]",
           "env.rewards.hop_ref_lean=[0.0,0.0,0.0]",
           "env.rewards.hop_ref_sigma=0.3", "env.control.default_joint_pos=[0.0,-0.5,1.0,0.0,0.0,-0.5,1.0,0.0]",
           "env.control.leg_action_scale=0.25")


# ----------------------------------------------------------------------------------------------
# env.py: robot model, observations, Table III rewards, resets, randomization, state
# ----------------------------------------------------------------------------------------------
def test_model_names_and_order():
    m = mujoco.MjModel.from_xml_path(R.ROBOT_XML)
    joints = [m.joint(i).name for i in range(m.njnt)]
    assert joints == ["root"] + R.JOINT_NAMES
    assert [m.actuator(i).name for i in range(m.nu)] == R.JOINT_NAMES
    assert [m.sensor(i).name for i in range(m.nsensor)] == R.SENSOR_NAMES
    assert m.opt.timestep == pytest.approx(0.005)
    assert sum(m.body_mass) == pytest.approx(22.263, abs=1e-3)   # TRON1's masses
    # default pose: wheels 0.28 m apart, touching the ground, directly under the hips
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.keyframe("home").id)
    mujoco.mj_forward(m, d)
    wl, wr = d.body("wheel_L").xpos, d.body("wheel_R").xpos
    assert abs(wl[1] - wr[1]) == pytest.approx(0.28, abs=1e-9)
    assert wl[2] == pytest.approx(0.127, abs=1e-3)
    assert wl[0] == pytest.approx(0.0, abs=1e-9)
    assert list(m.actuator_ctrlrange[:, 1]) == [80, 80, 80, 40, 80, 80, 80, 40]


def test_layout_sizes():
    e = make_env(4, overrides=FLAT)
    o = e.reset()
    assert e.num_obs == sum(s for _, s in e.obs_layout) == 30
    assert e.num_privileged == sum(s for _, s in e.privileged_layout) == 30 + 3 + 1 + 17 * 11 + 6 + 9
    assert o["obs"].shape == (4, 30) and o["privileged"].shape == (4, e.num_privileged)
    assert o["obs_history"].shape == (4, e.history_len, 30)
    # the stand-up actor's rule reads projected gravity at o_t[3:6] (dynawm.GRAVITY): it must be there
    from dynawm import GRAVITY
    names = [n for n, size in e.obs_layout for _ in range(size)]
    assert names[GRAVITY] == ["projected_gravity"] * 3
    assert np.allclose(o["obs"][:, GRAVITY], e.projected_gravity, atol=0.2)   # the same, up to observation noise


def test_reward_terms_on_hand_built_state():
    e = make_env(2, overrides=FLAT)
    e.reset()
    e.base_lin_vel = np.array([[0.5, 0.1, 0.0], [0.3, 0.0, 0.0]])
    e.commands = np.array([[0.3, 0.2], [0.3, 0.0]])
    e.base_ang_vel = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    assert e._reward_tracking_lin_vel() == pytest.approx([math.exp(-8.3 * 0.05), 1.0])
    assert e._reward_tracking_ang_vel() == pytest.approx([math.exp(-8.3 * 0.04), 1.0])
    e.projected_gravity = np.array([[0.6, 0.0, -0.8], [0.0, 0.0, -1.0]])
    assert e._reward_orientation() == pytest.approx([0.6, 0.0])
    # upside down, ||g_xy|| is small again; env.rewards.orientation_past_horizontal makes it 2 - ||g_xy|| there
    e.projected_gravity = np.array([[0.6, 0.0, 0.8], [0.0, 0.0, 1.0]])
    assert e._reward_orientation() == pytest.approx([0.6, 0.0])
    e.cfg["rewards"]["orientation_past_horizontal"] = True
    assert e._reward_orientation() == pytest.approx([1.4, 2.0])
    e.projected_gravity = np.array([[0.6, 0.0, -0.8], [0.0, 0.0, -1.0]])
    assert e._reward_orientation() == pytest.approx([0.6, 0.0])
    e.cfg["rewards"]["orientation_past_horizontal"] = False
    e.wheel_pos_b = np.array([[[0, 0.15, 0], [0, -0.15, 0]], [[0, 0.14, 0], [0, -0.14, 0]]])
    assert e._reward_feet_distance() == pytest.approx([0.02, 0.0])
    q = np.tile(e.default_joint_pos, (2, 1))
    q[0, 1] = 0.25          # hip_L: 0.25 - 0.05 = 0.2 over the threshold; hip_R at default -0.5
    q[1, 2] += 0.3          # knee_L bent 0.3 rad more
    e.joint_pos = q
    assert e._reward_hip_rate() == pytest.approx([0.2, 0.0])
    assert e._reward_joint_pos_bias() == pytest.approx([0.75, 0.3])
    assert e._reward_leg_pos_bias() == pytest.approx([0.75, 0.3])
    e.wheel_contact = np.array([[True, False], [False, False]])
    assert e._reward_no_fly() == pytest.approx([1.0, 2.0])
    e.actions = np.ones((2, 8))
    e.last_actions = np.full((2, 8), 0.5)
    e.last_last_actions = np.zeros((2, 8))
    assert e._reward_action_rate() == pytest.approx([2.0, 2.0])          # 8 x 0.5^2
    assert e._reward_action_smoothness() == pytest.approx([0.0, 0.0])    # 1 - 2 x 0.5 + 0
    e.torques = np.full((2, 8), 10.0)
    assert e._reward_torques() == pytest.approx([800.0, 800.0])


def test_total_reward_is_weighted_sum_of_logged_terms():
    e = make_env(4, overrides=FLAT + ("env.randomization.enabled=false",))
    e.reset()
    rng = np.random.default_rng(1)
    total = np.zeros(4)
    for _ in range(5):
        before = e.episode_sums.copy()
        _, r, d, _ = e.step(rng.uniform(-0.3, 0.3, (4, 8)).astype(np.float32))
        assert not d.any()
        total += r
    # episode_sums holds weight x term x dt per term; their sum is the reward
    assert e.episode_sums.sum(1) == pytest.approx(total, rel=1e-5)
    # each logged term is its function on the post-step state, times its weight, times dt
    step_terms = e.episode_sums - before
    for name in ("orientation", "tracking_lin_vel", "joint_pos_bias"):
        k = e.reward_terms.index(name)
        expect = getattr(e, f"_reward_{name}")() * e.reward_scales[name] * 0.02
        assert step_terms[:, k] == pytest.approx(expect, rel=1e-9)


def test_every_stairs_lane_trains_both_groups():
    """6 lanes and 1 student in 4: "i % 4 == 0" put students on lanes 0, 2, 4 only; now 2 of 8 on each."""
    import dynawm as D
    lanes = [dict(LANE, riser=h, num_steps=2) for h in (0.06, 0.08, 0.10, 0.12, 0.14, 0.16)]
    e = make_env(48, overrides=("env.terrain.mode=stairs",), lanes=lanes)
    cfg = C.load_config(None, ())
    tr = D.DynaWM(D.Agent(cfg, e.num_obs, e.num_privileged, e.history_len, e.num_actions), cfg, e.num_envs, "cpu")
    students = tr.is_student.numpy()
    assert np.bincount(e.terrain_type[students], minlength=6).tolist() == [2] * 6
    assert np.bincount(e.terrain_type[~students], minlength=6).tolist() == [6] * 6


def test_no_nan_after_many_random_steps():
    e = make_env(16, seed=3)
    o = e.reset()
    rng = np.random.default_rng(0)
    for _ in range(150):
        o, r, d, info = e.step(rng.uniform(-1, 1, (16, 8)).astype(np.float32))
        for v in o.values():
            assert np.isfinite(v).all()
        assert np.isfinite(r).all() and np.isfinite(info["final_privileged"]).all()
        assert info["time_outs"].dtype == bool and not (info["time_outs"] & ~d).any()
    assert o["obs_history"][:, -1] == pytest.approx(o["obs"])


def test_a_long_history_shifts_each_step_and_restarts_at_an_episode_start():
    e = make_env(3, overrides=(*FLAT, "env.observation.history_len=50", "env.init.fallen_prob=0.0"))
    o = e.reset()
    assert o["obs_history"].shape == (3, 50, 30) and (o["obs_history"] == o["obs"][:, None]).all()
    seen = [o["obs"]]
    for t in range(60):
        if t == 59:
            e._qvel[1, 0] = 1e6                          # robot 1 blows up: its episode ends and starts again
        o, _, done, _ = e.step(np.zeros((3, 8), np.float32))
        seen.append(o["obs"])
    assert done.tolist() == [False, True, False]
    seen = np.array(seen)                                # (61, 3, 30): every o_t the robots saw, oldest first
    np.testing.assert_array_equal(o["obs_history"][0], seen[-50:, 0])
    assert (o["obs_history"][1] == o["obs"][1]).all()    # a fresh episode's history is its first o_t repeated


def test_randomized_parameters_in_range_and_distinct():
    e = make_env(64)
    e.reset()
    r = e.cfg["randomization"]
    for name, key in [("friction", "friction"), ("restitution", "restitution"), ("added_mass", "added_base_mass"),
                      ("motor_strength", "motor_strength"), ("kp_factor", "kp_factor"), ("kd_factor", "kd_factor")]:
        v = getattr(e, name)
        assert (v >= r[key][0]).all() and (v <= r[key][1]).all(), name
        assert len(np.unique(v)) == 64, name
    for k, key in enumerate(("com_x", "com_y", "com_z")):
        assert (np.abs(e.com_offset[:, k]) <= r[key][1]).all()
    # and they reach the simulations: per-robot base mass and wheel friction
    assert e.batch.expanded("body_mass")[:, e.base_body] == pytest.approx(e.base_mass0 + e.added_mass)
    wheel = e.model.geom("wheel_L").id
    assert e.batch.expanded("geom_friction")[:, wheel, 0] == pytest.approx(e.friction)


def test_reset_touches_only_named_robots():
    e = make_env(6, overrides=FLAT)
    e.reset()
    for _ in range(5):
        e.step(np.full((6, 8), 0.1, np.float32))
    qpos, qvel, cmd = e._qpos.copy(), e._qvel.copy(), e.commands.copy()
    mass = e.batch.expanded("body_mass").copy()
    e._reset_robots(np.array([1, 4]))
    keep = [0, 2, 3, 5]
    assert np.array_equal(e._qpos[keep], qpos[keep]) and np.array_equal(e._qvel[keep], qvel[keep])
    assert np.array_equal(e.commands[keep], cmd[keep])
    assert np.array_equal(e.batch.expanded("body_mass")[keep], mass[keep])
    assert not np.array_equal(e._qpos[[1, 4]], qpos[[1, 4]])
    assert (e.episode_step[[1, 4]] == 0).all() and (e.episode_step[keep] == 5).all()


def rollout(seed, steps=20, n=6):
    e = make_env(n, seed=seed)
    o = e.reset()
    rng = np.random.default_rng(seed)
    out = [o["privileged"]]
    for _ in range(steps):
        o, r, d, _ = e.step(rng.uniform(-1, 1, (n, 8)).astype(np.float32))
        out += [o["privileged"], o["obs"], r]
    return out


def test_seeded_rollout_reproducible():
    a, b, c = rollout(5), rollout(5), rollout(6)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not all(np.array_equal(x, y) for x, y in zip(a, c))


def test_state_dict_resumes_exactly():
    rng = np.random.default_rng(2)
    acts = rng.uniform(-1, 1, (20, 6, 8)).astype(np.float32)
    a = make_env(6, seed=1)
    a.reset()
    for t in range(10):
        a.step(acts[t])
    state = a.state_dict()
    b = make_env(6, seed=1)          # same config and seed: same terrain
    b.reset()
    b.step(acts[0])                  # put it in another state first
    b.load_state_dict(state)
    assert np.array_equal(a.get_observations()["obs"], b.get_observations()["obs"])
    for t in range(10, 20):
        oa, ra, da, _ = a.step(acts[t])
        ob, rb, db, _ = b.step(acts[t])
        assert np.array_equal(oa["privileged"], ob["privileged"]) and np.array_equal(ra, rb)
        assert np.array_equal(da, db)
    with pytest.raises(ValueError, match="terrain"):
        make_env(6, seed=2).load_state_dict(state)


def test_state_dict_keys_are_the_checkpoint_format():
    # the keys that checkpoints' env_state holds; the stair aids' four came later: a state without them loads
    # and leaves them at their reset values, a state without any other key is refused
    e = make_env(2, overrides=FLAT)
    e.reset()
    state = e.state_dict()
    assert list(state) == [
        "commands", "actions", "last_actions", "last_last_actions", "last_joint_vel", "last_base_vel_w", "torques",
        "episode_step", "command_timer", "heading_cmd", "episode_sums", "commanded_distance", "obs_history",
        "friction", "restitution", "added_mass", "com_offset", "motor_strength", "kp_factor", "kd_factor",
        "terrain_level", "env_origins", "_expected_time", "down_steps", "start_state", "stood_up",
        "wheel_air_time", "stall_anchor", "stall_timer", "climb_best", "since_touch", "touch_ground", "since_landing", "sim",
            "terrain_checksum", "rng", "noise_rng", "last_obs", "num_envs"]
    state["stall_timer"][:] = 0.5               # state_dict holds copies
    e.load_state_dict(state)
    assert e.stall_timer.tolist() == [0.5, 0.5]
    e.reset()
    e.load_state_dict({k: v for k, v in state.items() if k not in SA.StairAids.STATE_ARRAYS})
    assert e.stall_timer.tolist() == [0.0, 0.0]
    with pytest.raises(ValueError, match="lacks 'commands'"):
        e.load_state_dict({k: v for k, v in state.items() if k != "commands"})


def test_unstable_simulation_is_reset_and_counted():
    a, b = make_env(4, overrides=FLAT), make_env(4, overrides=FLAT)
    for e in (a, b):
        e.reset()
        e.step(np.zeros((4, 8), np.float32))
    a._qvel[2] = 1e9        # blows up robot 2 only
    oa, ra, da, ia = a.step(np.zeros((4, 8), np.float32))
    ob, rb, db, ib = b.step(np.zeros((4, 8), np.float32))
    assert ia["num_unstable"] == 1 and ib["num_unstable"] == 0
    assert da[2] and not ia["time_outs"][2] and a.episode_step[2] == 0
    keep = [0, 1, 3]
    assert np.array_equal(oa["privileged"][keep], ob["privileged"][keep])
    assert np.array_equal(ra[keep], rb[keep])
    assert np.isfinite(oa["privileged"]).all() and ra[2] == 0.0
    assert np.abs(a._qvel[2]).max() < 1.0      # back at rest


def test_restitution_mapping():
    # e = 0 is a critically damped contact; e/2 = 0.5 rebounds: z = ln 2 / sqrt(pi^2 + ln^2 2)
    z = R.restitution_to_dampratio(np.array([0.0, 1.0]))
    assert z[0] == pytest.approx(1.0, abs=1e-2)
    assert z[1] == pytest.approx(math.log(2) / math.sqrt(math.pi ** 2 + math.log(2) ** 2))


def test_heading_command_steers_with_clipped_gain():
    e = make_env(3, overrides=FLAT)
    e.reset()
    yaw = R.yaw_of(e.base_quat)
    # errors +1 rad, -0.2 rad, and -6 rad which wraps to 2*pi - 6 = +0.2832 rad
    e.heading_cmd[:] = yaw + np.array([1.0, -0.2, -6.0])
    e._update_heading_command()
    gain, (lo, hi) = e.cfg["commands"]["heading_gain"], e.cfg["commands"]["ang_vel_z"]
    assert (gain, lo, hi) == (0.5, -0.3, 0.3)
    assert e.commands[:, 1] == pytest.approx([0.3, -0.1, 0.5 * (2 * math.pi - 6.0)], abs=1e-9)


def test_curriculum_promotes_after_half_a_tile_and_demotes_short_runs():
    e = make_env(4)
    e.terrain_level[:] = 3
    e.env_origins[:] = 0.0
    e.base_pos[:, :2] = [[4.5, 0.0], [0.0, 1.0], [1.0, 0.0], [3.0, 3.0]]   # 4.5, 1, 1, 4.24 m from the centre
    e.commanded_distance[:] = [20.0, 4.0, 1.0, 20.0]   # m the commands asked for
    e._update_curriculum(np.arange(4))
    # > 4 m (tile_size / 2): up; < half the commanded distance: down; else stay; 4.24 m: up
    assert list(e.terrain_level) == [4, 2, 3, 4]


def test_terrain_level_by_type_pools_repeated_columns():
    e = make_env(14)
    types = e.terrain.types
    assert types.count("stairs_up") == 2
    e.terrain_level[:] = np.arange(14)          # robot i is on column i % 7
    by_type = e.terrain_level_by_type()
    cols = [c for c, t in enumerate(types) if t == "stairs_up"]
    expect = np.mean([i for i in range(14) if i % 7 in cols])
    assert by_type["stairs_up"] == pytest.approx(expect)
    assert by_type["flat"] == pytest.approx(np.mean([i for i in range(14) if i % 7 == types.index("flat")]))
    assert list(by_type) == list(dict.fromkeys(types))


# ----------------------------------------------------------------------------------------------
# stair_aids.py: stepping-aid rewards, the reference hop, the stall termination (not in the paper)
# ----------------------------------------------------------------------------------------------
def test_stairs_air_time_pays_flight_on_stairs_up_tiles_only():
    # curriculum grid of 7 columns: robot i is on column i % 7; columns 2 and 3 are stairs_up
    e = make_env(7, overrides=("env.rewards.scales.stairs_air_time=100.0",))
    e.reset()
    assert e.aids.on_stairs_up.tolist() == [False, False, True, True, False, False, False]
    assert "stairs_air_time" in e.reward_terms
    e.commands[:, 0] = 0.5
    e.commands[3, 0] = 0.05          # below the 0.1 m/s command gate
    # left wheel: 0.40 s of flight ends now -> pays 0.40 - 0.15 = 0.25; right wheel: 0.70 s -> capped at 0.35
    e.aids.touchdown_air_time = np.tile([0.40, 0.70], (7, 1))
    assert e.aids._reward_stairs_air_time() == pytest.approx([0, 0, 0.60, 0, 0, 0, 0])
    e.aids.touchdown_air_time[:] = 0.10   # short hops pay nothing (no negative part)
    assert e.aids._reward_stairs_air_time() == pytest.approx(np.zeros(7))


def test_stepping_aids_everywhere_pay_on_every_tile_and_a_bad_value_is_refused():
    e = make_env(7, overrides=("env.rewards.scales.stairs_air_time=100.0", "env.rewards.stepping_aids_where=everywhere"))
    e.reset()
    e.commands[:, 0] = 0.5
    e.commands[3, 0] = 0.05          # the command gate still holds
    e.aids.touchdown_air_time = np.tile([0.40, 0.70], (7, 1))     # 0.25 + 0.35 per robot, as above
    assert e.aids._reward_stairs_air_time() == pytest.approx([0.60, 0.60, 0.60, 0, 0.60, 0.60, 0.60])
    with pytest.raises(C.ConfigError, match="stepping_aids_where"):
        make_env(2, overrides=("env.rewards.stepping_aids_where=flat",))


def test_stairs_clearance_pays_lifted_wheel_height_on_stairs_up_tiles():
    e = make_env(7, overrides=("env.rewards.scales.stairs_clearance=3.0",))
    e.reset()
    assert e.wheel_radius == pytest.approx(0.127)
    e.commands[:, 0] = 0.5
    col = 2                                             # robot 2 is on a stairs-up tile
    x, y = e.env_origins[col, :2]                       # the flat spawn platform at the tile centre
    ground = float(e.terrain.height_at(np.array(x), np.array(y)))
    # left wheel lifted 0.05 m (pays 0.05 / 0.2), right wheel 0.30 m (capped at 1); robot 3 on the ground
    e.wheel_pos_w[col] = [[x, y + 0.14, ground + 0.127 + 0.05], [x, y - 0.14, ground + 0.127 + 0.30]]
    e.wheel_contact[col] = False
    e.wheel_contact[3] = True
    r = e.aids._reward_stairs_clearance()
    assert r[col] == pytest.approx(1.25)
    assert r[3] == 0.0 and r[[0, 1, 4, 5, 6]].tolist() == [0.0] * 5     # in contact / not a stairs-up tile


def test_stairs_mode_pays_the_aids_on_every_lane_and_logs_the_fraction_climbed():
    e = make_env(3, overrides=("env.terrain.mode=stairs", "env.rewards.scales.stairs_clearance=3.0"), lanes=[LANE])
    e.reset()
    assert e.aids.on_stairs_up.all()                  # a stairs-practice stage: every lane climbs
    # lane: first riser at run_up 2.0 m, top at 2.0 + 10 x 0.32 = 5.2 m; bases before, at 3.6 m (half) and past
    e.base_pos[:, 0] = [1.0, 3.6, 7.0]
    assert e._episode_stats(np.arange(3))["stairs_climbed"] == pytest.approx((0.0 + 0.5 + 1.0) / 3)
    c = make_env(7)
    c.reset()
    assert "stairs_climbed" not in c._episode_stats(np.arange(7))   # curriculum: distance moves levels instead


def test_stairs_climb_pays_new_height_under_both_wheels_once():
    e = make_env(3, overrides=("env.terrain.mode=stairs", "env.rewards.scales.stairs_climb=1.0"), lanes=[LANE])
    e.reset()
    x0 = np.broadcast_to(e.stairs_start_x, (3,))             # the first 0.16 m riser of each robot's lane
    ground = e.aids._ground_under_wheels()
    assert e.aids.climb_best == pytest.approx(ground)              # the ratchet starts at the spawn ground
    e.commands[:, 0] = 0.5
    # robot 0: both wheels over tread 1 (+0.16 m); robot 1: one wheel still before the riser; robot 2: over
    # tread 2 (+0.32 m) but already credited with it
    e.wheel_pos_w[0, :, 0] = x0[0] + 0.1
    e.wheel_pos_w[1, :, 0] = [x0[1] + 0.1, x0[1] - 0.1]
    e.wheel_pos_w[2, :, 0] = x0[2] + 0.4
    e.aids.climb_best[2] = ground[2] + 0.32
    assert e.aids._reward_stairs_climb() == pytest.approx([0.16 / e.dt, 0.0, 0.0])
    e.commands[0, 0] = 0.05                                   # the command gate of the aids
    assert e.aids._reward_stairs_climb()[0] == 0.0
    # the step moves the ratchet up to the ground under the wheels, never down
    e.reset()
    e.aids.climb_best[:] = -1.0
    e.step(np.zeros((3, 8), np.float32))
    assert e.aids.climb_best == pytest.approx(e.aids._ground_under_wheels())


def test_riser_distance_and_the_reference_hop_on_a_box_lane():
    e = make_env(3, overrides=("env.terrain.mode=stairs", "env.rewards.scales.stairs_hop_ref=2.0", *HOP_REF), lanes=[LANE])
    e.reset()
    e.commands[:, 0] = 0.5
    e.base_quat[:] = [1.0, 0.0, 0.0, 0.0]                 # heading +x, up the lane
    y = e.base_pos[:, 1].copy()
    r = e.wheel_radius
    # first riser (0.16 m) at x = run_up = 2.0 m. Robot 0: left wheel's front 0.10 m before it; right wheel's
    # centre 0.05 m before it (front 0.077 m over the riser). Robot 1 far back, robot 2 on the first tread.
    e.wheel_pos_w[0] = [[2.0 - r - 0.10, y[0] + 0.14, r], [2.0 - 0.05, y[0] - 0.14, r + 0.02]]
    e.wheel_pos_w[1] = [[1.0, y[1] + 0.14, r], [1.0, y[1] - 0.14, r]]
    e.wheel_pos_w[2] = [[2.1, y[2] + 0.14, 0.16 + r], [2.1, y[2] - 0.14, 0.16 + r]]
    d = e.aids.riser_distance(0.2, 0.03)
    # the 1 cm height map puts the riser face within one sample (0.01 m) past x = 2.0
    assert 0.10 - 1e-9 <= d[0, 0] <= 0.11 + 1e-9 and -0.077 - 1e-9 <= d[0, 1] <= -0.067 + 1e-9
    assert np.isinf(d[1]).all()                            # no riser within 0.2 m
    # on the tread the ground is 0.16 m: the next riser (0.32 m) is 2.32 - 2.1 - r = 0.093 m ahead
    assert ((0.093 - 1e-9 <= d[2]) & (d[2] <= 0.103 + 1e-9)).all()
    e.wheel_pos_w[2, :, 0] = 1.0                         # robot 2 back on the run-up: no riser, no aid
    # zones [0.2, 0.1, 0.04]: d 0.10-0.11 is the extension (q_ref 0.6, at d <= 0.1) or the crouch (1.6);
    # place the left wheel at 0.15 (crouch, q_ref 1.6) to stay clear of the edge. Right: tuck, q_ref 2.2.
    e.wheel_pos_w[0, 0, 0] = 2.0 - r - 0.15
    e.joint_pos[:, 2] = 1.6 - 0.15                       # knee_L 0.15 rad short of the crouch reference
    e.joint_pos[:, 6] = 2.2                              # knee_R on the tuck reference
    assert e.aids._reward_stairs_hop_ref() == pytest.approx([1.0 + math.exp(-0.25), 0.0, 0.0])
    e.commands[0, 0] = 0.05                              # not told to drive: no aid
    assert e.aids._reward_stairs_hop_ref()[0] == 0.0


def test_hop_reference_zones_and_actions():
    # zones [0.2, 0.1, 0.04] m, knee [1.6, 0.6, 2.2] rad
    d = np.array([0.25, 0.15, 0.07, 0.0, -0.2, np.inf])
    q = SA.phase_values(SA.distance_phase(d, [0.2, 0.1, 0.04]), [1.6, 0.6, 2.2])
    assert np.isnan(q[[0, 5]]).all() and q[1:5].tolist() == [1.6, 0.6, 2.2, 2.2]
    # as actions: default knee 1.0 / hip -0.5, 0.25 rad per unit; knee (q - 1) / 0.25, hip (-q / 2 + 0.5) / 0.25
    e = make_env(2, overrides=("env.terrain.mode=stairs", *HOP_REF), lanes=[LANE])
    e.reset()
    e.commands[:, 0] = 0.5
    e.base_quat[:] = [1.0, 0.0, 0.0, 0.0]
    y, r = e.base_pos[:, 1].copy(), e.wheel_radius
    # robot 0: left wheel's front 0.15 m before the first riser (x = 2.0 m), right 0.30 m; robot 1 far back
    e.wheel_pos_w[0] = [[2.0 - r - 0.15, y[0] + 0.14, r], [2.0 - r - 0.30, y[0] - 0.14, r]]
    e.wheel_pos_w[1] = [[1.0, y[1] + 0.14, r], [1.0, y[1] - 0.14, r]]
    a = e.hop_ref_actions()
    # the leading (left) wheel sets both legs: crouch, knee 1.6
    assert a[0, [2, 6]] == pytest.approx([2.4, 2.4]) and a[0, [1, 5]] == pytest.approx([-1.2, -1.2])
    assert np.isnan(a[0, [0, 3, 4, 7]]).all() and np.isnan(a[1]).all()
    # a lean of 0.1 rad in the crouch zone: hip (-1.6 / 2 + 0.1 + 0.5) / 0.25 = -0.8, knee unchanged
    e.cfg["rewards"]["hop_ref_lean"] = [0.1, 0.2, 0.3]
    a = e.hop_ref_actions()
    assert a[0, [2, 6]] == pytest.approx([2.4, 2.4]) and a[0, [1, 5]] == pytest.approx([-0.8, -0.8])
    e.commands[0, 0] = 0.0                               # not told to drive: no reference
    assert np.isnan(e.hop_ref_actions()[0]).all()


def test_stall_termination_ends_robots_that_do_not_move_when_told_to():
    over = FLAT + ("env.randomization.enabled=false", "env.termination.stall_time_s=0.99",
                   "env.termination.stall_distance=0.2", "env.commands.resample_time_s=100.0",
                   "env.rewards.scales.stall=-1500.0")
    e = make_env(2, overrides=over)
    e.reset()
    e.commands[:, 0] = [0.5, 0.05]             # robot 1 is below the 0.1 m/s gate: never a stall
    e.step(np.zeros((2, 8), np.float32))
    assert e.aids.stall_timer.tolist() == [pytest.approx(0.02), 0.0]    # the gated robot's clock stays at 0
    e.aids.stall_timer[:] = 0.98                   # 0.98 s without moving; one more step (0.02 s) passes 0.99 s
    e.aids.stall_timer[1] = 0.0
    _, _, done, info = e.step(np.zeros((2, 8), np.float32))
    assert done.tolist() == [True, False] and not info["time_outs"].any()
    # the stall term (weight -1500 here) paid robot 0 its penalty, -1500 x 0.02 s = -30, at that step
    assert info["episode"]["rew_stall"] == pytest.approx(-30.0 / (2 * 0.02))   # per s of its 2-step episode
    assert e.aids.stall_timer[0] == 0.0            # reset with the robot
    # moving stall_distance restarts the clock from the new position
    e.aids.stall_timer[:] = 0.9
    anchor = e.aids.stall_anchor.copy()
    e.base_pos[0, :2] = anchor[0] + [0.15, 0.15]    # 0.21 m away
    e.commands[:, 0] = 0.5
    e.aids._update_stall_timer()
    assert e.aids.stall_timer.tolist() == [0.0, pytest.approx(0.92)]
    assert e.aids.stall_anchor[0] == pytest.approx(anchor[0] + 0.15) and e.aids.stall_anchor[1] == pytest.approx(anchor[1])
    assert make_env(1, overrides=FLAT).cfg["termination"]["stall_time_s"] == 0.0   # off by default (the paper)


def test_wheel_air_time_counts_flight_and_touchdown():
    e = make_env(2, overrides=FLAT + ("env.randomization.enabled=false",))
    e.reset()
    assert "stairs_air_time" not in e.reward_terms      # weight 0 (the paper): neither computed nor logged
    lift = np.zeros((2, 8), np.float32)
    lift[0, 1], lift[0, 2] = -2.0, 4.0                    # robot 0 folds its left leg: hip up, knee in
    flew = 0
    for _ in range(10):
        e.step(lift)
        flew += not e.wheel_contact[0, 0]
    assert flew >= 3 and e.wheel_contact[1].all()
    assert e.aids.wheel_air_time[0, 0] == pytest.approx(flew * 0.02) and e.aids.wheel_air_time[1].max() == 0.0
    for _ in range(50):
        e.step(np.zeros((2, 8), np.float32))
        if e.aids.touchdown_air_time[0, 0] > 0:
            break
    assert e.aids.touchdown_air_time[0, 0] >= flew * 0.02 - 1e-9 and e.aids.wheel_air_time[0, 0] == 0.0


# ----------------------------------------------------------------------------------------------
# terrain.py: stairs lanes, curriculum tiles, collision geometry, flat world
# ----------------------------------------------------------------------------------------------
def test_stair_lane_exact_riser_and_tread():
    lanes = [dict(LANE, tread=t, riser=h) for t in (0.26, 0.32, 0.35) for h in (0.12, 0.20)]
    e = make_env(len(lanes), overrides=("env.terrain.mode=stairs",), lanes=lanes)
    T = e.terrain
    for i, lane in enumerate(lanes):
        prof = T.heights[:, int(round((T.lane_y[i] - T.y0) / T.hs))]
        jumps = np.flatnonzero(np.abs(np.diff(prof)) > 1e-6)
        assert len(jumps) == 10
        assert np.diff(prof)[jumps] == pytest.approx(np.full(10, lane["riser"]), abs=1e-6)
        assert np.diff(jumps) * T.hs == pytest.approx(np.full(9, lane["tread"]), abs=1e-9)
        assert prof.max() == pytest.approx(10 * lane["riser"], abs=1e-5)
    assert e.stairs_top_x[1] == pytest.approx(2.0 + 10 * 0.26)


def test_curriculum_stairs_tile_exact():
    e = make_env(6)
    T = e.terrain
    cfg = e.cfg["terrain"]
    col = cfg["types"].index("stairs_down")
    for level in (0, 9):
        step = cfg["step_height"][0] + (cfg["step_height"][1] - cfg["step_height"][0]) * level / 9
        assert T.labels[level, col] == pytest.approx(step)
        ox, oy, _ = T.origins[level, col]
        n = int(round(cfg["tile_size"] / T.hs))
        ix = int(round((ox - T.x0) / T.hs))
        iy0 = int(round((oy - T.y0) / T.hs)) - n // 2
        prof = T.heights[ix, iy0:iy0 + n]   # a line across the tile through its centre
        d = np.diff(prof)
        jumps = np.flatnonzero(np.abs(d) > 1e-6)
        assert np.abs(d[jumps]) == pytest.approx(np.full(len(jumps), step), abs=1e-5)
        inner = np.diff(jumps)[np.diff(jumps) < 10]      # treads, not the centre platform
        assert inner * T.hs == pytest.approx(np.full(len(inner), cfg["step_tread"]))
    assert T.labels[:, cfg["types"].index("flat")] == pytest.approx(np.zeros(10))


def test_stairs_boxes_match_the_height_map():
    lanes = [dict(LANE, tread=0.35, riser=0.18, num_steps=3, lip=0.01)]
    e = make_env(1, overrides=("env.terrain.mode=stairs",), lanes=lanes)
    m, T = e.model, e.terrain
    assert m.ngeom == len(e.robot_geoms) + 1 + 3 * 2     # robot, ground plane, 3 steps + 3 lips
    # every step box's top face is the height map's plateau at its centre
    for k in range(3):
        g = m.geom(f"step{2 * k}")
        x, y, top = g.pos[0], g.pos[1], g.pos[2] + g.size[2]
        assert top == pytest.approx(0.18 * (k + 1))
        assert T.height_at(np.array([x]), np.array([y]))[0] == pytest.approx(top, abs=1e-6)
        assert g.pos[0] - g.size[0] == pytest.approx(2.0 + 0.35 * k)     # the riser sits at its edge


def _middle_lane_run(lanes, overrides, steps=20):
    """Robot 1 of three (one per lane) dropped with its right wheel over lane 0's third tread, driving forward
    on the reference hop's legs where defined; returns its qpos, s_t, o_t, rewards and dones, stacked over steps."""
    e = make_env(3, overrides=("env.terrain.mode=stairs", *overrides), lanes=lanes)
    obs = e.reset()
    T = e.terrain
    x = T.lane_start_x[1] + 2.5 * lanes[1]["tread"]
    top = 3 * lanes[1]["riser"]
    e._qpos[1, 0:3] = (x, T.lane_y[1] - 0.95, top + e.nominal_height + 0.02)   # wheels 0.14 m either side of it
    e.batch.forward(ids=[1])
    rows = []
    for _ in range(steps):
        a = np.nan_to_num(e.hop_ref_actions()).astype(np.float32)
        a[:, 3] = a[:, 7] = 0.4                                                 # wheels: about 0.5 m/s
        obs, rew, done, _ = e.step(a)
        rows.append((e._qpos[1].copy(), obs["privileged"][1], obs["obs"][1], rew[1], done[1]))
    return [np.array(r) for r in zip(*rows)]


@pytest.mark.parametrize("overrides", [
    ("env.observation.noise.enabled=false", "env.randomization.enabled=false"),        # an evaluation scene
    ("env.rewards.scales.stairs_hop_ref=10.0", "env.rewards.scales.stairs_climb=100.0",   # a training lane: aids,
     "env.terrain.stairs.flat_field_columns=2", "env.observation.noise.enabled=true",      # noise, the flat field
     "env.randomization.enabled=true")])
def test_a_lanes_trajectory_does_not_depend_on_the_lanes_beside_it(overrides):
    """The same lane between twins, then between a 20 cm and a 4 cm lane: bit-identical for the robot on it, though
    its right wheel and scan reach over lane 0 (a lane's robot collides with and senses its own lane only)."""
    mid = dict(LANE, riser=0.12)
    twins = _middle_lane_run([mid, mid, mid], overrides)
    others = _middle_lane_run([dict(LANE, riser=0.20), mid, dict(LANE, riser=0.04)], overrides)
    assert not twins[4].any()                        # no reset of robot 1 in the window: one episode compared
    for a, b in zip(twins, others):
        assert np.array_equal(a, b)
    # its own lane is still under it: dropped over its own tread instead, it lands there (0.36 m up)
    e = make_env(1, overrides=("env.terrain.mode=stairs", "env.randomization.enabled=false"), lanes=[mid])
    e.reset()
    e._qpos[0, 0:3] = (e.terrain.lane_start_x[0] + 2.5 * mid["tread"], e.terrain.lane_y[0], 0.36 + e.nominal_height + 0.02)
    e.batch.forward()
    for _ in range(15):
        e.step(np.zeros((1, 8), np.float32))
    assert e.base_pos[0, 2] == pytest.approx(0.36 + e.nominal_height, abs=0.05)
    # and where a wheel is over lane 0, robot 1's world is flat ground there: height 0 under it, lane 0's own 0.36
    y0 = e.terrain.lane_y[0]
    three = make_env(3, overrides=("env.terrain.mode=stairs",), lanes=[mid, mid, mid])
    x = np.array([[three.terrain.lane_start_x[0] + 2.5 * mid["tread"]]] * 2)
    assert three.terrain.height_at(x, np.array([[y0], [y0]]), np.array([0, 1])).ravel() == pytest.approx([0.36, 0.0])


def test_observation_noise_does_not_shift_with_other_robots_resets():
    """A neighbour's reset draws its randomization and command from env.rng; robot 1's noisy o_t is unchanged."""
    runs = []
    for reset_neighbour in (False, True):
        e = make_env(3, seed=4, overrides=FLAT)
        e.reset()
        rows = []
        for t in range(6):
            if t == 2 and reset_neighbour:
                e._reset_robots(np.array([0]))
            rows.append(e.step(np.zeros((3, 8), np.float32))[0]["obs"][1])
        runs.append(np.array(rows))
    assert e.cfg["observation"]["noise"]["enabled"] and np.array_equal(*runs)


def test_risers_passed_by_a_robot_placed_on_a_known_tread():
    lanes = [dict(LANE, riser=0.12), dict(LANE, riser=0.12, num_steps=4)]
    e = make_env(3, overrides=("env.terrain.mode=stairs", "env.terrain.stairs.flat_field_columns=1",
                               "env.init.fallen_prob=0.0", "env.randomization.enabled=false"), lanes=lanes)
    e.reset()
    T = e.terrain
    assert e.risers_passed().tolist() == [0, 0, 0]                    # the run-up, the run-up, the field
    for x, want in ((2.5, 3), (0.6, 1), (-0.3, 0)):                   # treads past the first riser
        e._qpos[:2, 0] = T.lane_start_x[0] + x * LANE["tread"]
        e._qpos[:2, 2] = max(0.0, np.ceil(x)) * 0.12 + e.nominal_height + 0.005
        e.batch.forward()
        e._refresh_state()
        assert e.risers_passed()[:2].tolist() == [want, want], x
    e._qpos[:2, 0] = T.lane_start_x[0] + 8.5 * LANE["tread"]          # past lane 1's four risers, on its landing
    e.batch.forward()
    e._refresh_state()
    assert e.risers_passed()[:2].tolist() == [9, 4]


def test_the_contact_cue_fires_when_a_wheel_meets_the_riser_not_before_nor_on_flat_ground():
    """hop_ref_cue contact: robot 0 is moved toward its lane's first riser, the leading wheel's front 10, 5, 2 cm from
    its face, then touching it, at last onto the tread; robot 1 the same on the flat field. The clock starts at the touch, the phases follow
    hop_ref_times (crouch, extension at 0.09 s, tuck at 0.25 s) with hop_ref_wheel's wheel actions, and the flat
    field's robot never hops. After the landing the wheels brake (hop_ref_brake_wheel) for hop_ref_brake_s, the legs
    the policy's. hop_probe.py's per-robot hop with the same values gives the same actions."""
    import hop_probe
    over = ("env.terrain.mode=stairs", "env.terrain.stairs.flat_field_columns=1", "env.init.fallen_prob=0.0",
            "env.randomization.enabled=false", "env.rewards.hop_ref_cue=contact", "env.rewards.hop_ref_times=[0.09,0.25]",
            "env.rewards.hop_ref_wheel=[-0.3,0.8,0.1]", "env.rewards.hop_ref_brake_s=0.09",
            "env.rewards.hop_ref_brake_wheel=0.2", *HOP_REF)
    e = make_env(2, overrides=over, lanes=[LANE])
    e.reset()
    e.commands[:, 0] = 0.5
    riser = e.terrain.lane_start_x[0]
    seen, knees, wheels = [], [], []
    rows = {"knee": np.tile([1.6, 0.6, 2.2], (2, 1)), "lean": np.zeros((2, 3)), "wheel": np.tile([-0.3, 0.8, 0.1], (2, 1)),
            "times": np.tile([0.09, 0.25], (2, 1)), "brake": np.tile([0.09, 0.2], (2, 1))}
    probe = hop_probe.per_robot_reference(rows)
    for gap in (0.10, 0.05, 0.02) + (0.0,) * 16:
        e._qpos[:, 0] = e._qpos[:, 0] - e.wheel_pos_w[:, :, 0].max(1) + riser - e.wheel_radius - gap
        e.batch.forward()
        e._refresh_state()
        e.aids.after_physics()
        seen.append(e.aids.since_touch.copy())
        knees.append(e.hop_ref_actions()[:, 2] * 0.25 + 1.0)      # knee_L reference (rad)
        wheels.append(e.hop_ref_actions()[:, [3, 7]])
        np.testing.assert_array_equal(probe(e), e.hop_ref_actions())
    seen, knees, wheels = np.array(seen), np.array(knees), np.array(wheels)
    assert np.isnan(seen[:3, 0]).all() and seen[3:, 0] == pytest.approx(0.02 * np.arange(16))
    assert np.isnan(seen[:, 1]).all() and np.isnan(knees[:, 1]).all()           # the flat field: no riser, no hop
    assert np.isnan(knees[:3, 0]).all()
    assert knees[3:8, 0] == pytest.approx([1.6] * 5) and knees[8:16, 0] == pytest.approx([0.6] * 8)   # 0-0.08, 0.1-0.24 s
    assert knees[16:, 0] == pytest.approx([2.2] * 3)                              # the tuck from 0.26 s
    assert np.isnan(wheels[:3]).all() and np.isnan(wheels[:, 1]).all()
    assert (wheels[3:8, 0] == -0.3).all() and (wheels[8:16, 0] == 0.8).all() and (wheels[16:, 0] == 0.1).all()
    # landed: both wheels' centres 5 cm onto the first tread; the next riser (0.32 m on) is within the 0.2 m
    # lookahead of the wheels' fronts, but the hop is over; the brake holds the wheels at 0.2 for 0.09 s (5 steps)
    e._qpos[:, 0] += e.wheel_radius + 0.05
    e._qpos[0, 2] += LANE["riser"]
    e.batch.forward()
    e._refresh_state()
    assert np.isfinite(e.aids.riser_distance(0.2, 0.03)[0]).all()
    braked = []
    for _ in range(6):
        e.aids.after_physics()
        assert np.isnan(e.aids.since_touch).all()
        a = e.hop_ref_actions()
        np.testing.assert_array_equal(probe(e), a)
        assert np.isnan(np.delete(a, [3, 7], axis=1)).all() and np.isnan(a[1]).all()
        braked.append(a[0, [3, 7]].tolist())
    assert braked[:5] == [[0.2, 0.2]] * 5 and np.isnan(braked[5]).all()
    with pytest.raises(C.ConfigError, match="hop_ref_cue"):
        make_env(1, overrides=("env.rewards.hop_ref_cue=sound",))
    with pytest.raises(C.ConfigError, match=r"hop_ref_wheel must be \[\] .* got \[0.1, 0.2\]"):
        make_env(1, overrides=("env.rewards.hop_ref_wheel=[0.1,0.2]",))


def test_hop_probe_starts_from_a_saved_hop_and_decodes_it_back(tmp_path):
    """A hop as hop_probe.py --save writes it, read by --init: the search's mean decodes to the saved knee, lean,
    wheels (null: the teacher's, NaN) and phase times; without --init the search starts at the distance cue's hop."""
    import json
    import hop_probe
    saved = {"knee": [2.4, -0.2, 2.4], "lean": [-0.3, 0.2, 0.6], "wheel": [-0.3, 0.7, None], "times": [0.09, 0.17]}
    (tmp_path / "hop.json").write_text(json.dumps(saved))
    mu, sd = hop_probe.initial_search(str(tmp_path / "hop.json"))
    p = hop_probe.decode(mu[None], (-0.5, 2.6), wheel_phases=2)
    assert p["knee"][0].tolist() == saved["knee"] and p["lean"][0].tolist() == saved["lean"]
    assert p["wheel"][0, :2].tolist() == [-0.3, 0.7] and np.isnan(p["wheel"][0, 2])
    assert p["times"][0] == pytest.approx(saved["times"])
    assert hop_probe.decode(mu[None], (0.0, 2.6), wheel_phases=0)["wheel"].shape == (1, 0)
    assert hop_probe.decode(mu[None], (0.0, 2.6), wheel_phases=2)["knee"][0, 1] == 0.0      # clipped to the range
    assert hop_probe.decode(mu[None], (0.0, 2.6), wheel_phases=2)["brake"][0, 0] == 0.0      # no brake searched
    mu0, sd0 = hop_probe.initial_search("")
    assert mu0[:6].tolist() == [1.6, 0.6, 2.2, 0.0, 0.0, 0.5] and (sd == sd0 / 2).all()
    # a saved brake comes back with --brake
    (tmp_path / "brake.json").write_text(json.dumps({**saved, "brake": [0.3, 0.1]}))
    mu, _ = hop_probe.initial_search(str(tmp_path / "brake.json"))
    assert hop_probe.decode(mu[None], (0.0, 2.6), 2, brake=True)["brake"][0].tolist() == [0.3, 0.1]


# -- §IV-A's fallen starts and recoverable falls -----------------------------------------------
FALLEN = ("env.init.fallen_prob=1.0", "env.init.fallen_offset=0.0", "env.randomization.enabled=false",
          "env.observation.noise.enabled=false")
# projected gravity (base frame) of each state: on its front the nose (+x) points down, on its left side +y does
GRAVITY_OF = {"front": (1.0, 0.0, 0.0), "back": (-1.0, 0.0, 0.0), "left": (0.0, 1.0, 0.0), "right": (0.0, -1.0, 0.0),
              "upside_down": (0.0, 0.0, 1.0)}     # not in the paper: a training-only fifth state, wheels up


def _contacts_now(e, i):
    """MuJoCo's contacts of robot i in its current state (a fresh mj_forward of its simulation)."""
    d = e.batch.get_data(i)
    mujoco.mj_forward(e.model, d)
    return d.ncon


@pytest.mark.parametrize("state", list(GRAVITY_OF))
@pytest.mark.parametrize("terrain", [FLAT, ("env.terrain.mode=stairs",), ()])   # flat, a stairs lane, every tile
def test_a_fallen_start_lies_in_its_state_and_touches_nothing(state, terrain):
    n = 7 if not terrain else 2                       # the curriculum: one robot per column (7 types)
    e = make_env(n, overrides=(*terrain, *FALLEN, f"env.init.fallen_states=[{state}]"),
                 lanes=[LANE, dict(LANE, riser=0.20)])
    e.reset()
    assert e.projected_gravity == pytest.approx(np.tile(GRAVITY_OF[state], (n, 1)), abs=1e-9)
    assert (e.start_state == 0).all() and not e.is_upright().any()
    for i in range(n):
        assert _contacts_now(e, i) == 0               # no geom in penetration, nor touching
    for _ in range(25):                               # it comes to rest on the ground within 0.5 s, not ended
        _, _, done, _ = e.step(np.zeros((n, 8), np.float32))
        assert not done.any()
    assert all(_contacts_now(e, i) > 0 for i in range(n)) and e.is_down().all()


def test_the_pose_offset_perturbs_roll_and_pitch_only_so_far():
    e = make_env(64, overrides=(*FLAT, "env.init.fallen_prob=1.0", "env.init.fallen_offset=0.3"))
    e.reset()
    g = np.abs(e.projected_gravity)
    main = g[np.arange(64), g[:, :2].argmax(1)]       # the axis that points down: |cos| of the offsets >= cos 0.3 ^ 2
    assert (main >= np.cos(0.3) ** 2 - 1e-9).all() and (main < 1 - 1e-4).any()
    assert set(e.start_state.tolist()) == {0, 1, 2, 3}        # all four states drawn


def test_fallen_prob_is_the_share_of_fallen_starts_and_zero_draws_nothing():
    e = make_env(2000, overrides=(*FLAT, "env.init.fallen_prob=0.25"))
    e.reset()
    assert np.mean(e.start_state >= 0) == pytest.approx(0.25, abs=0.03)
    a, b = (make_env(6, seed=3, overrides=(*FLAT, "env.init.fallen_prob=0.0", f"env.termination.down_time_s={t}"))
            for t in (0.0, 5.0))
    a.reset(), b.reset()
    assert np.array_equal(a._qpos, b._qpos) and (a.start_state == -1).all()


def test_fallen_on_lanes_false_lays_only_the_flat_fields_robots():
    """Stairs layout of 2 lanes and 1 flat-field column, every reset lying: with env.init.fallen_on_lanes false the
    lane robots (columns 0, 1) start upright and the field's (column 2) lying; with the default every robot lies."""
    over = ("env.terrain.mode=stairs", "env.terrain.stairs.flat_field_columns=1", *FALLEN)
    e = make_env(6, overrides=(*over, "env.init.fallen_on_lanes=false"), lanes=[LANE, LANE])
    e.reset()
    assert e.on_lane.tolist() == [True, True, False] * 2
    assert (e.start_state[e.on_lane] == -1).all() and (e.start_state[~e.on_lane] >= 0).all()
    assert e.is_upright()[e.on_lane].all() and not e.is_upright()[~e.on_lane].any()
    e = make_env(6, overrides=over, lanes=[LANE, LANE])
    e.reset()
    assert (e.start_state >= 0).all()


def test_a_robot_lying_still_is_ended_only_after_down_time_and_unstable_and_timeout_still_end():
    e = make_env(3, overrides=(*FLAT, *FALLEN, "env.termination.down_time_s=1.0", "env.episode_length_s=3.0"))
    e.reset()
    zero = np.zeros((3, 8), np.float32)
    for t in range(49):                                # down for 0.98 s: not ended
        _, _, done, _ = e.step(zero)
        assert not done.any(), t
    _, _, done, info = e.step(zero)                    # 1.0 s down: ended, not a time-out
    assert done.all() and not info["time_outs"].any()
    # the time-out and an unstable simulation end an episode whatever the down timer
    long = make_env(2, overrides=(*FLAT, *FALLEN, "env.termination.down_time_s=100.0", "env.episode_length_s=0.5"))
    long.reset()
    for t in range(25):
        if t == 3:
            long._qvel[1, 0] = 1e6                     # robot 1 blows up
        _, _, done, info = long.step(np.zeros((2, 8), np.float32))
        if t == 3:
            assert done.tolist() == [False, True] and info["unstable"][1]
    assert done[0] and info["time_outs"][0]


def test_no_contact_bodies_ends_on_tilt_alone():
    # lying on its side with a tilt limit it cannot reach (|g_xy| <= 1): only its base's contact can end it
    for bodies, ends in (("[]", False), ("[base, abad_L, abad_R]", True)):
        e = make_env(2, overrides=(*FLAT, *FALLEN, "env.init.fallen_states=[left]", "env.termination.max_tilt=1.5",
                                   f"env.termination.contact_bodies={bodies}", "env.termination.down_time_s=0.1"))
        e.reset()
        ended = np.zeros(2, bool)
        for _ in range(30):
            ended |= e.step(np.zeros((2, 8), np.float32))[2]
        assert ended.tolist() == [ends, ends]
    with pytest.raises(C.ConfigError, match="no body 'tail'"):
        make_env(1, overrides=(*FLAT, "env.termination.contact_bodies=[base, tail]"))
    with pytest.raises(C.ConfigError, match="down_time_s > 0"):
        make_env(1, overrides=(*FLAT, "env.init.fallen_prob=0.5", "env.termination.down_time_s=0.0"))


def test_lying_still_pays_less_than_standing_still_under_any_command():
    """Table III's terms on two robots held still, one lying on its side and one standing: lying pays the tracking
    kernels a standing robot gets and loses the orientation penalty (-10 |g_xy| per s), whatever the command."""
    e = make_env(2, overrides=(*FLAT, *FALLEN, "env.init.fallen_states=[left]"))
    e.reset()
    e._qpos[1] = e.qpos_home + np.r_[e._qpos[1, :2], np.zeros(e.model.nq - 2)] * 0   # robot 1 upright at home
    e._qpos[1, :2] = e.base_pos[1, :2]
    e.batch.forward()
    e._refresh_state()
    assert not e.is_upright()[0] and e.is_upright()[1]
    for vx, wz in ((0.0, 0.0), (0.5, 0.0), (0.0, 0.3), (-0.6, -0.3)):
        e.commands[:] = (vx, wz)
        per_s = {n: fn() * e.reward_scales[n] for n, fn in zip(e.reward_terms, e._reward_fns)}
        total = sum(per_s.values())
        assert total[0] < total[1] - 9.0, (vx, wz)          # at least 9 of the 10 per s that lying costs
        assert per_s["orientation"][0] == pytest.approx(-10.0, abs=1e-6)


def test_the_upright_gate_pays_a_lying_robot_only_what_it_gates_off():
    """env.rewards.upright_gate (not in the paper): the gated terms times max(0, -g_z). One step of a robot on its
    side (g = (0, 1, 0), about 0 to pay) and one upright at home (g_z = -1, all of it), both at rest under a
    stand-still command, the same physics under each gate. Lying, `tracking` pays its two kernels (ungated at least
    half of 7 + 4 per s x 0.02 s: the robot settles as it lands) times the factor, `all` every term but
    orientation, which stays -10 x |g_xy| x 0.02 s, about -0.2; the upright robot is paid the same under every gate."""
    sums = {}
    for gate in ("none", "tracking", "all"):
        e = make_env(2, overrides=(*FLAT, *FALLEN, "env.init.fallen_states=[left]", f"env.rewards.upright_gate={gate}"))
        e.reset()
        e._qpos[1] = e.qpos_home
        e._qpos[1, :2] = e.base_pos[1, :2]
        e._qvel[:] = 0.0
        e.batch.forward()
        e._refresh_state()
        assert e.projected_gravity[0] == pytest.approx([0.0, 1.0, 0.0], abs=0.02)
        e.commands[:] = 0.0
        e.step(np.zeros((2, 8)))
        sums[gate] = dict(zip(e.reward_terms, e.episode_sums.T))
        factor = np.maximum(0.0, -e.projected_gravity[:, 2])
    assert factor[0] < 0.05 and factor[1] > 0.999
    none, tracking, every = sums["none"], sums["tracking"], sums["all"]
    assert none["tracking_lin_vel"][0] > 0.5 * 7.0 * 0.02 and none["tracking_ang_vel"][0] > 0.5 * 4.0 * 0.02
    for name in none:
        for gated, off in ((tracking, name.startswith("tracking_")), (every, name != "orientation")):
            assert gated[name] == pytest.approx(none[name] * np.where(off, factor, 1.0), rel=1e-9, abs=1e-12), name
    assert every["orientation"][0] == pytest.approx(-0.2, rel=0.05)
    with pytest.raises(C.ConfigError, match="upright_gate must be none, tracking or all, got 'some'"):
        make_env(1, overrides=("env.rewards.upright_gate=some",))


def test_the_stall_rule_leaves_the_flat_field_and_a_lying_robot_alone():
    over = ("env.terrain.mode=stairs", "env.terrain.stairs.flat_field_columns=1", "env.termination.stall_time_s=0.5",
            "env.init.fallen_prob=0.0", "env.randomization.enabled=false", "env.commands.lin_vel_x=[0.5,0.5]",
            "env.commands.heading=[0.0,0.0]")
    e = make_env(2, overrides=over, lanes=[LANE])      # robot 0 on the lane, robot 1 on the field, both told 0.5 m/s
    e.reset()
    for _ in range(30):                                # held in place by zeroing the base's velocity each step
        e._qvel[:, :6] = 0.0
        e._qpos[:, :2] = e.env_origins[:, :2]
        e.aids.after_physics()
    assert e.aids.stalled().tolist() == [True, False]
    e.aids.reset(np.arange(2))
    e._qpos[0, 3:7] = (np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0)      # robot 0 on its side: down
    e.batch.forward()
    e._refresh_state()
    e.down = e.is_down()                               # as env.step has it before the stair aids' hook
    assert e.down[0]
    for _ in range(30):
        e.aids.after_physics()
    assert not e.aids.stalled().any()


def test_stairs_heightfield_geometry_collides_with_the_height_map():
    overrides = ("env.terrain.mode=stairs", "env.terrain.stairs.geometry=heightfield",
                 "env.terrain.stairs.horizontal_scale=0.1")
    e = make_env(1, overrides=overrides, lanes=[LANE])
    types = {int(t) for t in e.model.geom_type}
    assert int(mujoco.mjtGeom.mjGEOM_HFIELD) in types and int(mujoco.mjtGeom.mjGEOM_BOX) not in types - {
        int(e.model.geom_type[e.model.geom("base").id])}
    # drop the robot onto the middle of the third tread (0.48 m up): the wheels come to rest on it
    e.reset()
    x = e.stairs_start_x[0] + 2.5 * LANE["tread"]
    assert e.terrain.height_at(np.array([x]), np.array([e.terrain.lane_y[0]]))[0] == pytest.approx(0.48)
    e._qpos[0, 0] = x
    e._qpos[0, 2] = 0.48 + e.nominal_height + 0.02
    e.batch.forward()
    for _ in range(10):
        e.step(np.zeros((1, 8), np.float32))
    assert e.base_pos[0, 2] == pytest.approx(0.48 + e.nominal_height, abs=0.03)
    with pytest.raises(C.ConfigError, match="geometry"):
        make_env(1, overrides=("env.terrain.mode=stairs", "env.terrain.stairs.geometry=mesh"), lanes=[LANE])


def test_flat_ground_reaches_as_far_as_one_episode_can_drive():
    """Forward-only commands of 0.3-0.6 m/s over 20 s: 1.5 * 0.6 * 20 + 0.5 = 18.5 m from the tile's origin, where
    the 5 m border ended 9 m out (robots drove off it and counted as falls). Border ceil(18.5 - 4) = 15 m."""
    e = make_env(2, overrides=(*FLAT, "env.commands.lin_vel_x=[0.3,0.6]", "env.episode_length_s=20.0",
                               "env.randomization.enabled=false"))
    T = e.terrain
    assert T.heights.shape == (int((8 + 2 * 15) / 0.5) + 1,) * 2
    ox, oy = T.origins[0, 0, :2]
    assert ox - T.x0 == pytest.approx(19.0) and T.x0 + (T.heights.shape[0] - 1) * T.hs - ox == pytest.approx(19.0)
    # a robot 18 m out, where the old map had ended, stands as one at the origin does
    e.reset()
    e._qpos[:, :2] = [[ox + 18.0, oy], [ox, oy]]
    e.batch.forward()
    for _ in range(10):
        _, _, done, _ = e.step(np.zeros((2, 8), np.float32))
        assert not done.any()
    assert e.base_pos[0, 2] == pytest.approx(e.base_pos[1, 2], abs=1e-3)
    # the default config: 1.5 * 0.8 * 20 + 0.5 = 24.5 m, border 21 m; other modes keep config's border
    assert TR.flat_world(C.load_config(None, FLAT)["env"])["border"] == 21.0
    assert TR.flat_world(C.load_config(None)["env"])["border"] == 5.0


def test_curriculum_stairs_tiles_collide_as_boxes_with_vertical_risers():
    e = make_env(1, overrides=("env.terrain.stairs_geometry=boxes",))
    T, m = e.terrain, e.model
    types = e.cfg["terrain"]["types"]
    assert T.geometry == "boxes" and len(T.boxes) > 0
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    gid = np.array([-1], np.int32)
    rng = np.random.default_rng(1)

    def surface(x, y):           # MuJoCo's surface height under (x, y): a ray from 5 m up
        return 5.0 - mujoco.mj_ray(m, d, np.array([x, y, 5.0]), np.array([0.0, 0.0, -1.0]), None, 1, -1, gid)

    for c in (types.index("stairs_up"), types.index("stairs_down")):
        for level in (0, 9):
            ox, oy, _ = T.origins[level, c]
            for x, y in rng.uniform(-4.0, 4.0, (100, 2)) + (ox, oy):
                h = T.heights[int(round((x - T.x0) / T.hs)), int(round((y - T.y0) / T.hs))]
                assert surface(x, y) == pytest.approx(h, abs=1e-4)
    # the riser is vertical: 1 mm either side of a riser line the surface differs by the full step
    c, level = types.index("stairs_up"), 9
    ox, oy, _ = T.origins[level, c]
    step = T.labels[level, c]
    ys = oy + np.arange(-3.0, 3.0, 0.001)
    prof = np.array([surface(ox, y) for y in ys])
    jumps = np.flatnonzero(np.abs(np.diff(prof)) > 1e-6)
    assert len(jumps) > 10 and np.abs(np.diff(prof)[jumps]) == pytest.approx(np.full(len(jumps), step), abs=1e-4)
    # height field only (the default): no boxes, and the terrain checksum tells the two apart
    h = make_env(1)
    assert h.terrain.boxes == [] and h.model.ngeom == m.ngeom - len(T.boxes)
    assert h._terrain_checksum() != e._terrain_checksum()
    with pytest.raises(C.ConfigError, match="stairs_geometry"):
        make_env(1, overrides=("env.terrain.stairs_geometry=mesh",))


# ----------------------------------------------------------------------------------------------
# config.py: unknown keys, ranges, legacy configs
# ----------------------------------------------------------------------------------------------
def test_bad_config_is_an_error_naming_the_key():
    with pytest.raises(C.ConfigError, match="env.terrain.foo"):
        C.load_config(None, ["env.terrain.foo=1"])
    with pytest.raises(C.ConfigError, match="env.randomization.friction"):
        C.load_config(None, ["env.randomization.friction=[1.5, 0.2]"])
    with pytest.raises(C.ConfigError, match="env.rewards.scales.bogus"):
        E.WheelLeggedEnv({"rewards": {"scales": {"bogus": 1.0}}}, 2)
    with pytest.raises(C.ConfigError, match="lanes\\[0\\]"):
        make_env(2, overrides=("env.terrain.mode=stairs",), lanes=[{"tread": 0.3}])
    with pytest.raises(C.ConfigError, match="not of the form"):
        C.apply_overrides({}, ["novalue"])


def test_upgrade_config_fills_legacy_values_and_names_other_gaps():
    cfg = C.load_config(None)
    del cfg["env"]["commands"]["heading_command"], cfg["env"]["terrain"]["stairs_geometry"]
    up, filled = C.upgrade_config(cfg)
    assert sorted(filled) == ["env.commands.heading_command", "env.terrain.stairs_geometry"]
    assert up["env"]["commands"]["heading_command"] is False
    assert up["env"]["terrain"]["stairs_geometry"] == "heightfield"
    assert "heading_command" not in cfg["env"]["commands"]           # the input is not modified
    assert C.upgrade_config(C.load_config(None))[1] == []
    del cfg["env"]["sim"]["dt"]
    with pytest.raises(C.ConfigError, match=r"env\.sim\.dt"):
        C.upgrade_config(cfg)


def test_frozen_robots_cost_no_physics_and_the_others_step_as_before():
    # evaluate.py freezes decided robots: they stand still, never end or reset; the active ones move exactly as
    # in a step of every robot (each robot is its own simulation)
    sets = ("env.terrain.mode=flat", "env.observation.noise.enabled=false", "env.randomization.enabled=false")
    a, b = make_env(6, overrides=sets), make_env(6, overrides=sets)
    a.reset(), b.reset()
    start = b._qpos.copy()
    active = np.array([True, False, True, False, True, False])
    rng = np.random.default_rng(0)
    for _ in range(10):
        act = rng.uniform(-0.3, 0.3, (6, 8)).astype(np.float32)
        _, _, done_a, _ = a.step(act)
        _, _, done_b, _ = b.step(act, active=active)
        assert not done_a.any() and not done_b[~active].any()
    np.testing.assert_array_equal(b._qpos[active], a._qpos[active])
    np.testing.assert_array_equal(b._qpos[~active], start[~active])          # frozen where they stood
    assert (b.episode_step[~active] == 0).all() and (b.episode_step[active] == 10).all()


def test_without_privileged_input_the_observations_are_the_same():
    # the deployed student's evaluation skips s_t (no height scan): o_t and its history, with their noise, are
    # the same draws
    a, b = make_env(4, seed=3), E.WheelLeggedEnv(C.load_config(None)["env"], 4, seed=3, privileged=False)
    oa, ob = a.reset(), b.reset()
    assert "privileged" in oa and "privileged" not in ob
    for _ in range(5):
        act = np.zeros((4, 8), np.float32)
        oa, _, _, ia = a.step(act)
        ob, _, _, ib = b.step(act)
    np.testing.assert_array_equal(oa["obs_history"], ob["obs_history"])
    assert ia["final_privileged"] is not None and ib["final_privileged"] is None


def test_the_standup_probe_scores_motions_and_refuses_a_bad_state(capsys):
    """standup_probe.py: one search iteration of 4 motions from the back gives a score in (-1, 1] (1 = upright at
    nominal height) and an upright count within the robots; a state that does not exist is one line, exit 2."""
    import standup_probe
    (best, upright), = standup_probe.search("back", 4, 1, 2)
    assert -1.0 < best <= 1.0 and 0 <= upright <= 4
    with pytest.raises(SystemExit) as e:
        standup_probe.main(["--states", "back,sideways"])
    assert e.value.code == 2 and "--states takes front,back,left,right, got 'back,sideways'" in capsys.readouterr().err
    # --max-action 2: the legs' targets within 2 x 0.25 rad of the default pose, also where the joint range is wider;
    # the wheels' actions stay within +-1
    s = standup_probe._Scene("back", 2, 1, max_action=2.0)
    default = np.array(s.ctl["default_joint_pos"])
    act, _ = s.decode(np.full((1, 9), 50.0))
    assert act[0, 0].tolist() == pytest.approx([2.0, 2.0, 2.0, 1.0, 2.0, 2.0, 2.0, 1.0])
    full = standup_probe._Scene("back", 2, 1)
    assert (full.hi - default)[[1, 2]].min() > 0.5            # hip and knee reach beyond 0.5 rad without the bound


def test_the_probe_saves_a_reference_standup_that_plays_in_the_policys_units(tmp_path):
    """standup_probe.py --save writes one motion per state that standup_ref.StandupReference reads: K keyframes of
    8 actions, increasing end steps, the stand-up test's horizon (5 s at 50 Hz = 250 steps), a rate in [0, 1]."""
    import json
    import standup_probe
    from standup_ref import StandupReference
    path = str(tmp_path / "refs.json")
    standup_probe.main(["--states", "back", "--robots", "4", "--iterations", "1", "--keyframes", "2", "--save", path])
    back = json.load(open(path))["states"]["back"]
    assert np.array(back["actions"]).shape == (2, 8) and back["horizon_steps"] == 250
    assert 0 < back["end_steps"][0] < back["end_steps"][1] and 0.0 <= back["upright_rate"] <= 1.0
    ref = StandupReference(path, ["back"]).actions_for(np.array([0]), np.array([0]), np.array([False]))
    assert np.allclose(ref, [back["actions"][0]])


def test_the_reference_standup_plays_each_states_keyframes_until_upright(tmp_path):
    """standup_ref.StandupReference by hand: front's keyframes [1]*8 to step 3 and [2]*8 after, back's [-1]*8 to
    step 5 and [-2]*8 after, both to a horizon of 20 steps; the config's state order (back first) indexes them."""
    import json
    from config import ConfigError
    from standup_ref import StandupReference
    path = tmp_path / "refs.json"
    motion = lambda a, b, ends: {"actions": [[a] * 8, [b] * 8], "end_steps": ends, "horizon_steps": 20}  # noqa: E731
    path.write_text(json.dumps({"states": {"front": motion(1, 2, [3, 10]), "back": motion(-1, -2, [5, 6])}}))
    ref = StandupReference(str(path), ["back", "front"])
    start = np.array([-1, 0, 1, 1, 1, 0])           # upright, back, front, front, front, back
    step = np.array([0, 5, 2, 3, 20, 0])
    stood_up = np.array([False] * 5 + [True])
    got = ref.actions_for(start, step, stood_up)[:, 0]
    # upright start: none; back at 5: its second keyframe; front at 2 and 3: first and second; at the horizon and
    # once upright: none
    np.testing.assert_array_equal(got, [np.nan, -2.0, 1.0, 2.0, np.nan, np.nan])
    # blended over 4 steps: front at 2 is half way from the default pose (0) to 1; at 5, 2 steps into its second
    # keyframe, half way from 1 to 2; back at 5, 0 steps into its second, still at its first (-1)
    blended = StandupReference(str(path), ["back", "front"], blend_steps=4)
    got = blended.actions_for(np.array([1, 1, 0]), np.array([2, 5, 5]), np.zeros(3, bool))[:, 0]
    np.testing.assert_allclose(got, [0.5, 1.5, -1.0])
    with pytest.raises(ConfigError, match="no such file"):
        StandupReference(str(tmp_path / "missing.json"), ["back"])
    with pytest.raises(ConfigError, match="has no motion for left"):
        StandupReference(str(path), ["back", "left"])


def test_the_standup_tracking_reward_pays_for_the_references_leg_pose_while_it_plays(tmp_path):
    """standup_track by hand: a motion of one keyframe, actions 0.4 on every leg joint (0.25 rad per unit: targets
    0.1 rad off the default pose). Legs on the targets pay 1; 0.5 rad off each, sigma 0.5: exp(-1); an upright start,
    and a robot that has been upright, 0."""
    import json
    path = tmp_path / "refs.json"
    motion = {"actions": [[0.4, 0.4, 0.4, 0.0, 0.4, 0.4, 0.4, 0.0]], "end_steps": [10], "horizon_steps": 250}
    path.write_text(json.dumps({"states": {"back": motion}}))
    e = make_env(4, overrides=FALLEN + FLAT + ("env.init.fallen_states=[back]", "env.rewards.scales.standup_track=1.0",
                                               f"env.rewards.standup_track_ref={path}", "env.rewards.standup_track_sigma=0.5",
                                               "env.control.leg_action_scale=0.25"))
    e.reset()
    e.episode_step[:] = 3
    e.start_state[:] = [0, 0, -1, 0]
    e.stood_up[:] = [False, False, False, True]
    target = e.default_joint_pos + 0.25 * np.array(motion["actions"][0])
    e.joint_pos[:] = target
    e.joint_pos[1, [0, 1, 2, 4, 5, 6]] += 0.5
    assert e.aids._reward_standup_track() == pytest.approx([1.0, math.exp(-1.0), 0.0, 0.0])
    assert "standup_track" in e.reward_terms
    assert make_env(1, overrides=FLAT).aids.standup is None           # weight 0: no motion file is read
