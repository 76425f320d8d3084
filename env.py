"""Vectorized MuJoCo environment: N bipedal-wheeled robots on one stair-terrain height field.

Paper: ../shared/paper/dynawm.tex, §III-C (rewards, Table III), §IV-A (terrain, domain randomization, Table IV).
The terrain is built by terrain.py and the config read by config.py; Table III's reward terms are rewards.py's, §IV-A's
fallen starts fallen.py's; the stair aids, which are not in the paper, live in stair_aids.py and are reached through
`self.aids` only (marked "stair aids" below).

Every robot lives in its own simulation of a `mujoco.batch.Batch`; all simulations share one terrain
height field. State is read and written through `Batch.bind()` arrays, so observations, rewards, PD
control and resets are numpy over robots with no Python loop over robots. Its benchmark: python bench.py env.
"""

from __future__ import annotations

import hashlib
import json

import mujoco
import numpy as np
from mujoco import batch as mjbatch

from config import ConfigError, check_ranges, default_env_config, merge_config
import fallen as fallen_starts
from rewards import TableIIIRewards
from robot import JOINT_NAMES, LEG, WHEEL, quat_rotate_inverse, restitution_to_dampratio, robot_spec, yaw_of
from stair_aids import StairAids
from terrain import Terrain, flat_world


UPRIGHT_TILT, UPRIGHT_HEIGHT = 0.3, 0.8     # upright: |g_xy| below this, base height at least this x nominal


# ----------------------------------------------------------------------------------------------
# The environment.
# ----------------------------------------------------------------------------------------------
class WheelLeggedEnv(TableIIIRewards):
    """N robots, each in its own simulation of one Batch, on one shared terrain.

    Observation layout (pieces in order, sizes in `obs_layout` / `privileged_layout`):
      o_t (proprioceptive, actor and student):
        ang_vel 3 (base frame, x0.25) | projected_gravity 3 | commands 2 (v_x x2, omega_z x0.25) |
        leg_joint_pos 6 (q - q_def) | joint_vel 8 (x0.05) | last_actions 8       -> 30
      s_t (privileged, teacher and critic) = clean o_t, then
        base_lin_vel 3 (base frame, x2) | base_height 1 (m above the terrain under the base) |
        height_scan nx*ny (clip(base_z - h - nominal_height, -1, 1), yaw-aligned grid) |
        wheel_contact_forces 6 (world frame, x0.01 per N) |
        dynamics_params 9 (friction, restitution, added mass kg, CoM offset xyz m, motor strength,
        kp factor, kd factor)
    The student's input is the history of o_t, `obs_history` (N, H, 30), oldest first.
    """

    def __init__(self, cfg_env: dict, num_envs: int, seed: int = 0, privileged: bool = True):
        """`privileged` False (an evaluation of the deployed student) skips s_t: no height scan, no "privileged"
        observation, no final_privileged, the same random draws otherwise."""
        self.cfg = cfg = merge_config(default_env_config(), cfg_env, "env.")
        check_ranges(cfg, "env.")
        self.num_envs = N = int(num_envs)
        if N < 1:
            raise ConfigError(f"num_envs must be >= 1, got {num_envs}")
        self.rng = np.random.default_rng(seed)
        # observation noise has its own stream, drawn (N, 30) every step: a robot's noise never shifts with the
        # draws of other robots' resets, so a lane's trajectory does not depend on its neighbours' falls
        self.noise_rng = np.random.default_rng([seed, 1])
        sim, ctl = cfg["sim"], cfg["control"]
        self.sim_dt, self.decimation = sim["dt"], sim["decimation"]
        self.dt = self.sim_dt * self.decimation
        self.max_episode_length = int(np.ceil(cfg["episode_length_s"] / self.dt))
        self.history_len = cfg["observation"]["history_len"]
        self.privileged = privileged

        # -- model: robot.xml + the terrain height field -----------------------------------------
        self.terrain = Terrain(flat_world(cfg), self.rng)
        try:
            spec = robot_spec(sim["wheel_shape"])
        except ValueError as e:
            raise ConfigError(str(e)) from None
        self.terrain.add_to_spec(spec)
        self.model = m = spec.compile()
        m.opt.timestep = self.sim_dt

        # ids looked up by name once
        self.joint_qpos = np.array([m.joint(j).qposadr[0] for j in JOINT_NAMES])
        self.joint_dof = np.array([m.joint(j).dofadr[0] for j in JOINT_NAMES])
        assert [m.actuator(i).name for i in range(m.nu)] == JOINT_NAMES
        self.base_body = m.body("base").id
        self.wheel_bodies = np.array([m.body("wheel_L").id, m.body("wheel_R").id])
        self.wheel_radius = float(m.geom("wheel_L").size[0])     # m
        bodies = [m.body(i).name for i in range(1, m.nbody)]
        for b in cfg["termination"]["contact_bodies"]:
            if b not in bodies:
                raise ConfigError(f"env.termination.contact_bodies: no body '{b}' in robot.xml (one of {bodies})")
        self.contact_bodies = np.array([m.body(b).id for b in cfg["termination"]["contact_bodies"]], np.int64)
        fallen_starts.check_config(cfg["init"], cfg["termination"])
        self._down_limit = max(1, int(np.ceil(cfg["termination"]["down_time_s"] / self.dt - 1e-6)))   # policy steps
        self.robot_geoms = np.array([i for i in range(m.ngeom) if m.geom_bodyid[i] != 0])
        key = m.keyframe("home")
        self.qpos_home = key.qpos.copy()
        self.nominal_height = float(key.qpos[2])
        self.base_mass0 = float(m.body_mass[self.base_body])

        self.default_joint_pos = np.array(ctl["default_joint_pos"], dtype=np.float64)
        if self.default_joint_pos.shape != (8,):
            raise ConfigError("env.control.default_joint_pos must have 8 values")
        self.torque_limit = np.where(np.isin(np.arange(8), WHEEL), ctl["torque_limit_wheel"], ctl["torque_limit_leg"])
        self.kp0 = np.where(np.isin(np.arange(8), WHEEL), 0.0, ctl["kp_leg"])
        self.kd0 = np.where(np.isin(np.arange(8), WHEEL), ctl["kd_wheel"], ctl["kd_leg"])

        # -- the batch and its live arrays -------------------------------------------------------
        self.batch = mjbatch.Batch(m, nsim=N, nthread=sim["nthread"])
        b = self.batch
        self._qpos, self._qvel, self._ctrl = b.bind("qpos"), b.bind("qvel"), b.bind("ctrl")
        self._time = b.bind("time")
        self._cfrc = b.bind("cfrc_ext")      # contact wrenches, from the start of the last substep
        self._xpos = b.bind("xpos")
        if cfg["init"]["fallen_prob"] > 0:   # outputs are copied out only once bound: the geoms, to lay a robot down
            self._geom_xpos, self._geom_xmat = b.bind("geom_xpos"), b.bind("geom_xmat")
        self._body_mass = b.expand("body_mass")
        self._body_ipos = b.expand("body_ipos")
        self._geom_friction = b.expand("geom_friction")
        self._geom_solref = b.expand("geom_solref")
        self.body_ipos0 = m.body_ipos[self.base_body].copy()

        # -- observation layout ------------------------------------------------------------------
        scan = cfg["observation"]["height_scan"]
        gx = np.linspace(*scan["x"], scan["nx"])
        gy = np.linspace(*scan["y"], scan["ny"])
        self.scan_points = np.stack(np.meshgrid(gx, gy, indexing="ij"), -1).reshape(-1, 2)
        self._scan_x, self._scan_y = self.scan_points.T.astype(np.float32)
        self.obs_layout = [("ang_vel", 3), ("projected_gravity", 3), ("commands", 2),
                           ("leg_joint_pos", 6), ("joint_vel", 8), ("last_actions", 8)]
        self.privileged_layout = [("proprio", self._size(self.obs_layout)), ("base_lin_vel", 3),
                                  ("base_height", 1), ("height_scan", len(self.scan_points)),
                                  ("wheel_contact_forces", 6), ("dynamics_params", 9)]
        self.num_obs = self._size(self.obs_layout)
        self.num_privileged = self._size(self.privileged_layout)
        self.num_actions = 8
        self._noise_vec = self._build_noise_vector()

        # -- per-robot state ---------------------------------------------------------------------
        self.commands = np.zeros((N, 2))            # v_x (m/s), omega_z (rad/s)
        self.actions = np.zeros((N, 8))
        self.last_actions = np.zeros((N, 8))
        self.last_last_actions = np.zeros((N, 8))
        self.last_joint_vel = np.zeros((N, 8))
        self.last_base_vel_w = np.zeros((N, 3))
        self.torques = np.zeros((N, 8))
        self.episode_step = np.zeros(N, np.int64)
        self.down_steps = np.zeros(N, np.int64)     # consecutive policy steps down (termination.down_time_s)
        self.down = np.zeros(N, bool)               # down at the last step (is_down)
        self.start_state = np.full(N, -1, np.int64)  # the episode's start: -1 upright, else fallen_states' index
        self.stood_up = np.zeros(N, bool)           # upright at some step of this episode
        self.command_timer = np.zeros(N)
        self.heading_cmd = np.zeros(N)   # rad, world-frame target heading (commands.heading_command)
        self.commanded_distance = np.zeros(N)
        self.obs_history = np.zeros((N, self.history_len, self.num_obs), np.float32)
        # randomized parameters (Table IV); factors are 1 and offsets 0 with randomization off
        self.friction = np.ones(N)
        self.restitution = np.zeros(N)
        self.added_mass = np.zeros(N)
        self.com_offset = np.zeros((N, 3))
        self.motor_strength = np.ones(N)
        self.kp_factor = np.ones(N)
        self.kd_factor = np.ones(N)
        # curriculum: a robot keeps its column (type / lane) and moves between rows (levels)
        n_levels, n_types = self.terrain.origins.shape[:2]
        self.terrain_type = np.arange(N) % n_types
        # stairs mode: robots on a stair lane (not on the flat field beside them, terrain.stairs.flat_field_columns)
        self.on_lane = (self.terrain_type < self.terrain.num_lanes) if self.terrain.mode == "stairs" \
            else np.zeros(N, bool)
        # each simulation collides with its own lane's boxes only (docs/choices.md#lanes): conaffinity 0 on the others'
        boxes, others = self.terrain.other_lanes_boxes(self.terrain_type)
        if len(boxes):
            aff, geoms = b.expand("geom_conaffinity"), np.array([m.geom(name).id for name in boxes])
            aff[:, geoms] = np.where(others, 0, aff[:, geoms])
        init_max = min(cfg["terrain"]["init_max_level"], n_levels - 1) if self.terrain.mode == "curriculum" else 0
        self.terrain_level = self.rng.integers(0, init_max + 1, N)
        self.env_origins = np.zeros((N, 3))
        self._expected_time = np.zeros(N)
        self._down = np.tile([0.0, 0.0, -1.0], (N, 1))
        # derived state, refreshed in place by _refresh_state
        self.base_pos, self.base_lin_vel, self.base_ang_vel = np.zeros((N, 3)), np.zeros((N, 3)), np.zeros((N, 3))
        self.base_quat, self.projected_gravity, self.base_lin_acc = np.zeros((N, 4)), np.zeros((N, 3)), np.zeros((N, 3))
        self.joint_pos, self.joint_vel = np.zeros((N, 8)), np.zeros((N, 8))
        self.wheel_forces, self.wheel_pos_b = np.zeros((N, 2, 3)), np.zeros((N, 2, 3))
        self.wheel_contact = np.zeros((N, 2), bool)
        self.wheel_pos_w = np.zeros((N, 2, 3))      # m, wheel centres in the world frame
        self.terrain_label = np.zeros(N)

        # -- stair aids (not in the paper, stair_aids.py): their state, reward terms and stall termination ----
        self.aids = StairAids(self)

        # -- rewards (Table III): term name -> weight; functions are `_reward_<name>`, rewards.py's or (aids) self.aids
        self.reward_scales = dict(cfg["rewards"]["scales"])
        fns = {n: getattr(self, f"_reward_{n}", None) or getattr(self.aids, f"_reward_{n}", None)
               for n in self.reward_scales}
        for name, fn in fns.items():
            if fn is None:
                raise ConfigError(f"env.rewards.scales: no reward term '{name}'")
        # a term weighted 0 is neither computed nor logged (legged_gym), so an unused aid costs nothing
        self.reward_terms = [n for n, w in self.reward_scales.items() if w != 0.0]
        self._reward_fns = [fns[n] for n in self.reward_terms]
        self.episode_sums = np.zeros((N, len(self.reward_terms)))
        # not in the paper (none): the terms paid x max(0, -g_z), nothing to a robot lying down; lying still under a
        # stand-still command otherwise tracks it and earns more than getting up (docs/experiments.md#lying-pays)
        gate = cfg["rewards"]["upright_gate"]
        if gate not in ("none", "tracking", "all"):
            raise ConfigError(f"env.rewards.upright_gate must be none, tracking or all, got {gate!r}")
        self._upright_gated = np.array([gate == "all" and n != "orientation" or gate == "tracking" and
                                        n.startswith("tracking_") for n in self.reward_terms], bool)

    @staticmethod
    def _size(layout):
        return sum(s for _, s in layout)

    def _build_noise_vector(self):
        """Uniform noise half-widths for each entry of o_t, in observation units."""
        nz, sc = self.cfg["observation"]["noise"], self.cfg["observation"]["scales"]
        per_piece = {"ang_vel": nz["ang_vel"] * sc["ang_vel"], "projected_gravity": nz["gravity"],
                     "commands": 0.0, "leg_joint_pos": nz["joint_pos"],
                     "joint_vel": nz["joint_vel"] * sc["joint_vel"], "last_actions": 0.0}
        return np.concatenate([np.full(s, per_piece[n]) for n, s in self.obs_layout]) * nz["level"]

    # ------------------------------------------------------------------------------------------
    # Public API
    # ------------------------------------------------------------------------------------------
    def reset(self) -> dict:
        """Reset every robot; return the observation dict."""
        self._reset_robots(np.arange(self.num_envs))
        self._update_heading_command()
        return self._observe(np.arange(self.num_envs), self._height_scan() if self.privileged else None)

    def step(self, actions: np.ndarray, active: np.ndarray = None):
        """Apply actions (N, 8) for one policy step (decimation physics steps).

        Returns (obs, reward, done, info), described in docs/reference.md. `active` (N bools; evaluation) steps only
        those robots: the others stand frozen, neither simulated nor ended nor reset, and cost no physics.
        """
        cfg = self.cfg
        clip = cfg["control"]["clip_actions"]
        self.actions = np.clip(np.asarray(actions, dtype=np.float64), -clip, clip)
        ctl = cfg["control"]
        q_target = self.default_joint_pos + ctl["leg_action_scale"] * self.actions
        qd_target = np.zeros_like(self.actions)
        qd_target[:, WHEEL] = ctl["wheel_action_scale"] * self.actions[:, WHEEL]
        kp = self.kp0 * self.kp_factor[:, None]
        kd = self.kd0 * self.kd_factor[:, None]

        unstable = np.zeros(self.num_envs, bool)
        frozen = np.zeros(self.num_envs, bool) if active is None else ~np.asarray(active, bool)
        for _ in range(self.decimation):
            q = self._qpos[:, self.joint_qpos]
            qd = self._qvel[:, self.joint_dof]
            # PD every physics step: legs track positions, wheels velocities (kp is 0 on the wheels)
            tau = kp * (q_target - q) + kd * (qd_target - qd)
            self.torques = np.clip(tau, -self.torque_limit, self.torque_limit) * self.motor_strength[:, None]
            self._ctrl[:] = self.torques
            unstable |= self._physics_step(unstable | frozen)
        self._expected_time[~frozen] += self.decimation * self.sim_dt

        self._refresh_state()
        # MuJoCo may reset an unstable simulation by itself (time back to 0, robot at qpos0): catch it
        unstable |= np.abs(self._time - self._expected_time) > 1e-6
        unstable |= ~np.isfinite(self._qvel).all(1) | (np.abs(self._qvel).max(1) > cfg["termination"]["max_qvel"])
        unstable |= ~np.isfinite(self._qpos).all(1)

        self.episode_step += ~frozen
        self.command_timer += self.dt
        self.commanded_distance += np.abs(self.commands[:, 0]) * self.dt
        self.down = self.is_down()       # the down rule's (termination.down_time_s) and the stall timer's
        self.aids.after_physics()        # stair aids: the wheels' flight times, the stall timer

        # rewards: each term times its weight and dt (reward per policy step = weighted rate x dt)
        terms = np.stack([fn() for fn in self._reward_fns], 1)
        if self._upright_gated.any():    # env.rewards.upright_gate, not in the paper
            terms[:, self._upright_gated] *= np.maximum(0.0, -self.projected_gravity[:, 2:3])
        terms = np.nan_to_num(terms) * np.array([self.reward_scales[n] for n in self.reward_terms]) * self.dt
        terms[unstable] = 0.0
        reward = terms.sum(1)
        self.episode_sums += terms
        self.aids.after_rewards()        # stair aids: the climb ratchet, once stairs_climb has paid this step

        time_out = self.episode_step >= self.max_episode_length
        terminated = self._terminated() | unstable
        done = (terminated | time_out) & ~frozen
        time_out &= ~terminated & ~frozen

        # s_{t+1} of a robot whose episode ends here is its state before the reset (timeout bootstrapping, WM targets)
        ids = np.flatnonzero(done)
        scan = ended = None
        if self.privileged:
            scan = self._height_scan()
            ended = self._privileged(self._proprio(clean=True, ids=ids), scan[ids], ids)

        info = {"time_outs": time_out, "final_privileged": None, "episode": {}, "unstable": unstable,
                "num_unstable": int(unstable.sum())}
        if len(ids):
            info["episode"] = self._episode_stats(ids)
            self._update_curriculum(ids)
            self._reset_robots(ids)
            if self.privileged:
                scan[ids] = self._height_scan(ids)

        resample = np.flatnonzero(self.command_timer >= self.cfg["commands"]["resample_time_s"])
        if len(resample):
            self._resample_commands(resample)
        self._update_heading_command()

        self.last_last_actions = self.last_actions
        self.last_actions = self.actions.copy()
        self.last_joint_vel = self.joint_vel.copy()
        self.last_base_vel_w = self._qvel[:, 0:3].copy()
        obs = self._observe(ids, scan)
        # a robot that goes on has s_{t+1} = its next privileged observation, with the command updated above
        # (resample, heading controller)
        if self.privileged:
            final_priv = self.last_obs["privileged"].copy()
            final_priv[ids] = ended
            final_priv[unstable] = 0.0
            info["final_privileged"] = final_priv
        info["terrain_level"] = float(self.terrain_level.mean())
        return obs, reward.astype(np.float32), done, info

    def _physics_step(self, failed: np.ndarray) -> np.ndarray:
        """One mj_step of every simulation not `failed` (unstable, or frozen); returns the mask of those that raised."""
        try:
            if failed.any():
                self.batch.step(ids=np.flatnonzero(~failed))
            else:
                self.batch.step()
        except mjbatch.SimulationError as e:
            bad = np.zeros(self.num_envs, bool)
            bad[np.asarray(e.ids)] = True
            return bad
        return np.zeros(self.num_envs, bool)

    # ------------------------------------------------------------------------------------------
    # State, observations
    # ------------------------------------------------------------------------------------------
    def _refresh_state(self, ids=slice(None)):
        """Derived per-robot quantities from the live arrays, for the robots `ids` (all by default)."""
        qpos, qvel = self._qpos[ids], self._qvel[ids]
        quat = qpos[:, 3:7]
        self.base_pos[ids] = qpos[:, 0:3]
        self.base_quat[ids] = quat
        self.base_lin_vel[ids] = quat_rotate_inverse(quat, qvel[:, 0:3])
        self.base_ang_vel[ids] = qvel[:, 3:6]          # free joint: angular velocity is in the body frame
        self.projected_gravity[ids] = quat_rotate_inverse(quat, self._down[ids])
        self.joint_pos[ids] = qpos[:, self.joint_qpos]
        self.joint_vel[ids] = qvel[:, self.joint_dof]
        self.base_lin_acc[ids] = (qvel[:, 0:3] - self.last_base_vel_w[ids]) / self.dt   # 0 after a reset
        self.wheel_forces[ids] = self._cfrc[ids][:, self.wheel_bodies, 3:6]              # world frame
        self.wheel_contact[ids] = np.linalg.norm(self.wheel_forces[ids], axis=2) > 1.0
        # xpos is from the start of the last substep, like cfrc_ext: take base and wheels from it alike
        xpos = self._xpos[ids]
        rel = xpos[:, self.wheel_bodies] - xpos[:, None, self.base_body]
        for k in range(2):
            self.wheel_pos_b[ids, k] = quat_rotate_inverse(quat, rel[:, k])
        self.wheel_pos_w[ids] = xpos[:, self.wheel_bodies]
        self.terrain_label[ids] = self.terrain.labels[self.terrain_level[ids], self.terrain_type[ids]]

    def _proprio(self, clean: bool, ids=slice(None)) -> np.ndarray:
        """o_t of the robots `ids` (all by default; noise is drawn for all robots only)."""
        sc = self.cfg["observation"]["scales"]
        o = np.concatenate([
            self.base_ang_vel[ids] * sc["ang_vel"],                              # 3
            self.projected_gravity[ids],                                         # 3
            self.commands[ids] * np.array([sc["lin_vel_cmd"], sc["ang_vel_cmd"]]),   # 2
            self.joint_pos[ids][:, LEG] - self.default_joint_pos[LEG],           # 6
            self.joint_vel[ids] * sc["joint_vel"],                               # 8
            self.actions[ids],                                                   # 8
        ], 1)
        if not clean and self.cfg["observation"]["noise"]["enabled"]:
            o = o + self.noise_rng.uniform(-1, 1, o.shape) * self._noise_vec
        return o

    def base_yaw(self, ids=slice(None)) -> np.ndarray:
        """(n,) rad, the heading of the robots `ids`: their base's yaw."""
        return yaw_of(self.base_quat[ids])

    def ground_height(self, x: np.ndarray, y: np.ndarray, ids=slice(None)) -> np.ndarray:
        """Terrain height under points x, y (leading axis: the robots `ids`) in each robot's own world: in stairs
        mode its lane alone (Terrain.height_at with its column), so that no lane's robot senses its neighbour."""
        return self.terrain.height_at(x, y, self.terrain_type[ids])

    def _height_scan(self, ids=slice(None)) -> np.ndarray:
        """clip(base_z - h - nominal height, -1, 1) on the yaw-aligned grid around the robots ids."""
        pos = self.base_pos[ids].astype(np.float32)      # float32: 187 points per robot, half the cost
        yaw = self.base_yaw(ids).astype(np.float32)
        c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        px, py = self._scan_x, self._scan_y
        h = self.ground_height(pos[:, :1] + c * px - s * py, pos[:, 1:2] + s * px + c * py, ids)
        return np.clip(pos[:, 2:3] - h - np.float32(self.nominal_height), -1.0, 1.0)

    def _privileged(self, proprio_clean, scan, ids=slice(None)) -> np.ndarray:
        """s_t of the robots `ids` (all by default) from their clean o_t and height scan."""
        sc = self.cfg["observation"]["scales"]
        pos = self.base_pos[ids]
        ground = self.ground_height(pos[:, 0], pos[:, 1], ids)
        dyn = np.concatenate([self.friction[ids, None], self.restitution[ids, None], self.added_mass[ids, None],
                              self.com_offset[ids], self.motor_strength[ids, None], self.kp_factor[ids, None],
                              self.kd_factor[ids, None]], 1)
        return np.concatenate([
            proprio_clean,                                                       # 30
            self.base_lin_vel[ids] * sc["lin_vel"],                              # 3
            (pos[:, 2] - ground)[:, None],                                       # 1
            scan,                                                                # nx * ny
            self.wheel_forces[ids].reshape(-1, 6) * sc["contact_force"],         # 6
            dyn,                                                                 # 9
        ], 1).astype(np.float32)

    def _observe(self, reset_ids, scan) -> dict:
        obs = self._proprio(clean=False).astype(np.float32)
        self.obs_history[:, :-1] = self.obs_history[:, 1:]
        self.obs_history[:, -1] = obs
        if len(reset_ids):   # a fresh episode's history is its first observation repeated
            self.obs_history[reset_ids] = obs[reset_ids, None]
        self.last_obs = {"obs": obs, "obs_history": self.obs_history.copy()}
        if self.privileged:
            self.last_obs["privileged"] = self._privileged(self._proprio(clean=True), scan)
        return self.get_observations()

    def get_observations(self) -> dict:
        """A copy of the observation dict returned by the last reset() or step()."""
        return {k: v.copy() for k, v in self.last_obs.items()}

    # ------------------------------------------------------------------------------------------
    # Stair aids (not in the paper): what dynawm.py, evaluate.py and their tests ask the env for
    # ------------------------------------------------------------------------------------------
    def hop_ref_actions(self) -> np.ndarray:
        """(N, 8) actions of the reference hop, NaN where there is none: StairAids.hop_ref_actions."""
        return self.aids.hop_ref_actions()

    @property
    def stall_timer(self) -> np.ndarray:
        """(N,) s since each robot last moved while told to drive (StairAids, termination.stall_time_s)."""
        return self.aids.stall_timer

    # ------------------------------------------------------------------------------------------
    # Termination, curriculum, resets
    # ------------------------------------------------------------------------------------------
    def is_down(self) -> np.ndarray:
        """(N,) robots down: contact on termination.contact_bodies above contact_force, or tilt above max_tilt."""
        t = self.cfg["termination"]
        tilt = np.linalg.norm(self.projected_gravity[:, :2], axis=1) > t["max_tilt"]
        if not len(self.contact_bodies):
            return tilt
        return tilt | (np.linalg.norm(self._cfrc[:, self.contact_bodies, 3:6], axis=2).max(1) > t["contact_force"])

    def is_upright(self) -> np.ndarray:
        """(N,) robots upright: |g_xy| < 0.3 and the base at least 0.8 x its nominal height above the terrain."""
        height = self.base_pos[:, 2] - self.ground_height(self.base_pos[:, 0], self.base_pos[:, 1])
        return (np.linalg.norm(self.projected_gravity[:, :2], axis=1) < UPRIGHT_TILT) & \
            (height >= UPRIGHT_HEIGHT * self.nominal_height)

    def _terminated(self) -> np.ndarray:
        """A robot down for termination.down_time_s on end (0: at its first step down, a fall ends the episode;
        > 0: a fall is recoverable, as the paper's fallen starts need), or stalled (stair aids)."""
        self.down_steps = np.where(self.down, self.down_steps + 1, 0)
        self.stood_up |= self.is_upright()
        return (self.down_steps >= self._down_limit) | self.aids.stalled()      # stair aids: the stall termination

    def _episode_stats(self, ids) -> dict:
        length_s = np.maximum(self.episode_step[ids], 1) * self.dt
        stats = {f"rew_{n}": float(np.mean(self.episode_sums[ids, k] / length_s))
                 for k, n in enumerate(self.reward_terms)}
        stats["length_s"] = float(length_s.mean())
        stats["terrain_level"] = float(self.terrain_level[ids].mean())
        fallen = ids[self.start_state[ids] >= 0]
        if len(fallen):                     # episodes that started lying down: the share that got upright
            stats["fallen_stood_up"] = float(self.stood_up[fallen].mean())
        lane = ids[self.on_lane[ids]]
        if len(lane):                       # fraction of its lane's flight the base had passed, 0..1
            start, top = self.stairs_start_x[lane], self.stairs_top_x[lane]
            stats["stairs_climbed"] = float(np.clip((self.base_pos[lane, 0] - start) / (top - start), 0, 1).mean())
        field = ids[~self.on_lane[ids]] if self.terrain.mode == "stairs" else ids[:0]
        if len(field) and "tracking_lin_vel" in self.reward_terms:   # flat driving beside the lanes
            k = self.reward_terms.index("tracking_lin_vel")
            stats["field_rew_tracking_lin_vel"] = float(np.mean(self.episode_sums[field, k] / length_s[~self.on_lane[ids]]))
        return stats

    def _update_curriculum(self, ids):
        """Up a level after covering half a tile, down after covering under half the commanded distance."""
        if self.terrain.mode != "curriculum" or not self.cfg["terrain"]["curriculum"]:
            return
        dist = np.linalg.norm(self.base_pos[ids, :2] - self.env_origins[ids, :2], axis=1)
        up = dist > self.cfg["terrain"]["tile_size"] / 2
        down = ~up & (dist < 0.5 * self.commanded_distance[ids])
        level = self.terrain_level[ids] + up - down
        n_levels = self.terrain.origins.shape[0]
        top = level >= n_levels                     # cleared the top level: start again anywhere
        level[top] = self.rng.integers(0, n_levels, top.sum())
        self.terrain_level[ids] = np.maximum(level, 0)

    def terrain_level_by_type(self) -> dict:
        """Mean curriculum level of the robots on each occupied terrain type (a type listed twice is pooled)."""
        out = {}
        for name in dict.fromkeys(self.terrain.types):
            on = np.isin(self.terrain_type, [c for c, t in enumerate(self.terrain.types) if t == name])
            if on.any():                       # fewer robots than columns leaves some types empty
                out[name] = float(self.terrain_level[on].mean())
        return out

    def _randomize(self, ids):
        r = self.cfg["randomization"]
        n = len(ids)
        if r["enabled"]:
            u = lambda key, size=n: self.rng.uniform(*r[key], size)  # noqa: E731
            self.friction[ids] = u("friction")
            self.restitution[ids] = u("restitution")
            self.added_mass[ids] = u("added_base_mass")
            self.com_offset[ids] = np.stack([u("com_x"), u("com_y"), u("com_z")], 1)
            self.motor_strength[ids] = u("motor_strength")
            self.kp_factor[ids] = u("kp_factor")
            self.kd_factor[ids] = u("kd_factor")
        else:
            self.friction[ids] = r["nominal_friction"]
            self.restitution[ids] = r["nominal_restitution"]
        self._write_dynamics(ids)

    def _write_dynamics(self, ids):
        """Write the robots' randomized parameters into their per-simulation model fields."""
        rg = self.robot_geoms
        self._geom_friction[np.ix_(ids, rg, [0])] = self.friction[ids, None, None]
        self._geom_solref[np.ix_(ids, rg, [1])] = restitution_to_dampratio(self.restitution[ids])[:, None, None]
        self._body_mass[ids, self.base_body] = self.base_mass0 + self.added_mass[ids]
        self._body_ipos[ids, self.base_body] = self.body_ipos0 + self.com_offset[ids]
        self.batch.set_const(ids)    # mass and CoM feed derived constants (subtree masses, inertias)

    def _resample_commands(self, ids):
        c, st = self.cfg["commands"], self.cfg["terrain"]["stairs"]
        vx, heading = self.rng.uniform(*c["lin_vel_x"], len(ids)), None
        if c["heading_command"]:
            heading = self.rng.uniform(*c["heading"], len(ids))
        # not in the paper: stairs mode may give the lanes commands of their own (forward, facing the stairs),
        # while the flat field beside them keeps env.commands (Table IV); the draws above keep the RNG stream
        lane = self.on_lane[ids]
        if lane.any() and st["lane_lin_vel_x"] is not None:
            vx[lane] = self.rng.uniform(*st["lane_lin_vel_x"], int(lane.sum()))
        if lane.any() and heading is not None and st["lane_heading"] is not None:
            heading[lane] = self.rng.uniform(*st["lane_heading"], int(lane.sum()))
        self.commands[ids, 0] = vx
        if heading is not None:    # ω_z follows in _update_heading_command, once the new yaw is known
            self.heading_cmd[ids] = heading
        else:
            self.commands[ids, 1] = self.rng.uniform(*c["ang_vel_z"], len(ids))
        self.command_timer[ids] = 0.0

    def _update_heading_command(self):
        """Heading mode: ω_z^cmd = clip(gain · wrap(ψ_cmd − ψ), Table IV's ω_z range), every step.

        With ω_z drawn directly, a robot told to turn drives circles of radius v/ω (1.7 m at 0.5 m/s,
        0.3 rad/s) and never gets the 4 m from its tile centre that promotes it, so the terrain
        curriculum stalled (levels 0-1 on every stairs tile after 290 iterations). Steering toward a
        heading (legged_gym's heading command) turns, then drives straight.
        """
        c = self.cfg["commands"]
        if not c["heading_command"]:
            return
        err = np.angle(np.exp(1j * (self.heading_cmd - self.base_yaw())))
        self.commands[:, 1] = np.clip(c["heading_gain"] * err, *c["ang_vel_z"])

    def _reset_robots(self, ids):
        """Fresh state, randomization and command for the robots `ids`, derived state refreshed; the others are
        untouched."""
        n = len(ids)
        self._randomize(ids)
        self.env_origins[ids] = self.terrain.origins[self.terrain_level[ids], self.terrain_type[ids]]
        self.batch.reset(ids=ids, keyframe=self.model.keyframe("home").id, stage=int(mujoco.mjtStage.mjSTAGE_NONE))
        qpos = np.tile(self.qpos_home, (n, 1))
        init = self.cfg["init"]
        xy = self.env_origins[ids, :2] + self.rng.uniform(-1, 1, (n, 2)) * init["xy_offset"]
        yaw = self.rng.uniform(*init["yaw"], n)
        if self.terrain.mode == "stairs":      # lanes: start at the lane's start, facing +x
            lane = self.on_lane[ids]
            xy[lane], yaw[lane] = self.env_origins[ids[lane], :2], 0.0
        # spawn above the highest terrain within reach of the wheels
        probe = np.linspace(-0.3, 0.3, 7)
        gx, gy = np.meshgrid(probe, probe, indexing="ij")
        ground = self.ground_height(xy[:, :1] + gx.ravel(), xy[:, 1:] + gy.ravel(), ids).max(1)
        qpos[:, 0:2] = xy
        qpos[:, 2] = ground + self.nominal_height + init["height_margin"]
        qpos[:, 3:7] = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], 1)
        factor = self.rng.uniform(*self.cfg["randomization"]["init_joint_factor"], (n, 1)) \
            if self.cfg["randomization"]["enabled"] else np.ones((n, 1))
        joint = self.default_joint_pos * factor
        joint[:, WHEEL] = 0.0
        qpos[:, 7 + np.arange(8)] = 0.0
        qpos[:, self.joint_qpos] = joint
        # §IV-A's fallen starts (fallen.py), drawn after every other draw: upright-only configs keep their RNG stream
        state = fallen_starts.draw_states(self.rng, init, n)
        if not init["fallen_on_lanes"]:     # not in the paper: the lanes keep upright starts, the field lies
            state = np.where(self.on_lane[ids], -1, state)
        lying = state >= 0
        if lying.any():
            qpos[lying, 3:7] = fallen_starts.lying_quats(self.rng, init, state[lying], yaw[lying])
        self._qpos[ids] = qpos
        self._qvel[ids] = 0.0
        self._ctrl[ids] = 0.0
        self.batch.forward(ids=ids)
        if lying.any():
            fallen_starts.lay_on_ground(self, ids[lying], init["height_margin"])
        self.start_state[ids] = state
        self.stood_up[ids] = False
        self.down_steps[ids] = 0
        self._time[ids] = 0.0
        self._expected_time[ids] = 0.0
        self.episode_step[ids] = 0
        self.episode_sums[ids] = 0.0
        self.commanded_distance[ids] = 0.0
        self.actions[ids] = 0.0
        self.last_actions[ids] = 0.0
        self.last_last_actions[ids] = 0.0
        self.last_joint_vel[ids] = 0.0
        self.last_base_vel_w[ids] = 0.0
        self._resample_commands(ids)
        self._refresh_state(ids)
        self.aids.reset(ids)             # stair aids: fresh flight times, stall timer and climb ratchet

    # ------------------------------------------------------------------------------------------
    # Stairs mode geometry, checkpoint state
    # ------------------------------------------------------------------------------------------
    @property
    def stairs_start_x(self):
        return self.terrain.lane_start_x[self.terrain_type]

    @property
    def stairs_top_x(self):
        return self.terrain.lane_top_x[self.terrain_type]

    @property
    def stairs_end_x(self):
        return self.terrain.lane_end_x[self.terrain_type]

    def risers_passed(self) -> np.ndarray:
        """(N,) risers of its lane that both wheels' centres are past (Terrain.risers_passed); 0 off the lanes."""
        return self.terrain.risers_passed(self.terrain_type, self.wheel_pos_w[:, :, 0].min(1))

    _STATE_ARRAYS = ("commands", "actions", "last_actions", "last_last_actions", "last_joint_vel",
                     "last_base_vel_w", "torques", "episode_step", "command_timer", "heading_cmd", "episode_sums",
                     "commanded_distance", "obs_history", "friction", "restitution", "added_mass",
                     "com_offset", "motor_strength", "kp_factor", "kd_factor", "terrain_level",
                     "env_origins", "_expected_time", "down_steps", "start_state",
                     "stood_up")      # then the stair aids' StairAids.STATE_ARRAYS
    _SIM_FIELDS = ("qpos", "qvel", "act", "qacc_warmstart", "ctrl", "time")

    def state_dict(self) -> dict:
        """Everything needed to continue exactly: simulation state, per-robot buffers, curriculum, RNG."""
        d = {k: np.array(getattr(self, k)) for k in self._STATE_ARRAYS}
        d.update(self.aids.state_dict())
        d["sim"] = {f: np.array(self.batch.bind(f)) for f in self._SIM_FIELDS}
        d["terrain_checksum"] = self._terrain_checksum()
        d["rng"] = json.dumps(self.rng.bit_generator.state)
        d["noise_rng"] = json.dumps(self.noise_rng.bit_generator.state)
        d["last_obs"] = self.get_observations()
        d["num_envs"] = self.num_envs
        return d

    def _terrain_checksum(self) -> str:
        boxes = np.array([np.concatenate(b) for b in self.terrain.boxes]).tobytes()
        return hashlib.sha1(self.terrain.heights.tobytes() + boxes).hexdigest()

    def load_state_dict(self, d: dict) -> None:
        """Restore a state_dict() of an environment built with the same config and num_envs."""
        if int(d["num_envs"]) != self.num_envs:
            raise ValueError(f"env state is for {d['num_envs']} robots, this env has {self.num_envs}")
        if d["terrain_checksum"] != self._terrain_checksum():
            raise ValueError("env state was saved on another terrain (different terrain config or seed)")
        for k in self._STATE_ARRAYS:
            if k not in d:
                raise ValueError(f"env state lacks '{k}'")
            getattr(self, k)[...] = np.asarray(d[k])
        self.aids.load_state_dict(d)
        self._write_dynamics(np.arange(self.num_envs))
        for f in self._SIM_FIELDS:
            self.batch.bind(f)[...] = np.asarray(d["sim"][f])
        self.batch.forward()
        self.rng.bit_generator.state = json.loads(d["rng"])
        if "noise_rng" not in d:
            raise ValueError("env state lacks 'noise_rng'")
        self.noise_rng.bit_generator.state = json.loads(d["noise_rng"])
        self.last_obs = {k: np.asarray(v).copy() for k, v in d["last_obs"].items()}
        self._refresh_state()
