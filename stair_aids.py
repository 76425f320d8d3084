"""Stair aids, env side: stepping-aid rewards, the reference hop and the stall termination (not in the paper).

None of this is in the paper (docs/choices.md): in its config every aid term weighs 0 and stall_time_s is 0, and
then the aids change nothing. WheelLeggedEnv holds one StairAids (`env.aids`) and calls it at marked points of its
step and reset; the reward terms `_reward_<name>` here are weighted by env.rewards.scales like Table III's.
"""

from __future__ import annotations

import numpy as np

from config import ConfigError
from robot import HIP, KNEE

RISER_SAMPLE = 0.01                     # m between the terrain samples of riser_distance


def hop_reference(d: np.ndarray, zones, knee) -> np.ndarray:
    """Knee reference (rad) of the reference hop (rewards.hop_ref_*) at riser distances `d` (m, any shape):
    knee[0] (crouch) for zones[0] >= d > zones[1], knee[1] (extension) for zones[1] >= d > zones[2], knee[2]
    (tuck) for d <= zones[2]; NaN outside the zones (no riser ahead, or too far). Any per-zone triple works
    as `knee` (hop_ref_actions passes the hip leans too)."""
    d0, d1, d2 = zones
    return np.select([(d <= d0) & (d > d1), (d <= d1) & (d > d2), d <= d2], [float(k) for k in knee], np.nan)


class StairAids:
    """The stair aids of one WheelLeggedEnv, reading the env's state; per-robot state of their own below."""

    # checkpoint state (env.state_dict); absent from checkpoints older than the aids: each keeps its reset value
    STATE_ARRAYS = ("wheel_air_time", "stall_anchor", "stall_timer", "climb_best")

    def __init__(self, env):
        self.env = env
        cfg, N = env.cfg, env.num_envs
        # robots whose column is a stairs-up tile: where the stepping aids (stairs_air_time, stairs_clearance) pay
        # (in stairs mode every lane climbs, so the aids pay everywhere: a stairs-practice stage, docs/experiments.md);
        # rewards.stepping_aids_where: everywhere pays them on every tile (a stepping stage, docs/experiments.md)
        stairs_up_cols = [c for c, t in enumerate(env.terrain.types) if t == "stairs_up"]
        self.on_stairs_up = np.isin(env.terrain_type, stairs_up_cols) | env.on_lane
        where = cfg["rewards"]["stepping_aids_where"]
        if where not in ("stairs_up", "everywhere"):
            raise ConfigError(f"env.rewards.stepping_aids_where must be stairs_up or everywhere, got '{where}'")
        self.aid_tiles = self.on_stairs_up | (where == "everywhere")
        # a term weighted 0 is not computed (env.reward_terms): keep the climb_best ratchet only while it pays
        self.climb_on = cfg["rewards"]["scales"]["stairs_climb"] != 0.0
        self.wheel_air_time = np.zeros((N, 2))      # s each wheel has been off the ground, 0 in contact
        self.touchdown_air_time = np.zeros((N, 2))  # s of flight that ended at this step (0 if none)
        self.climb_best = np.zeros(N)               # m, highest ground under both wheels this episode (stairs_climb)
        self.stall_anchor = np.zeros((N, 2))        # m, base xy where the robot last moved stall_distance
        self.stall_timer = np.zeros(N)              # s since then

    # ------------------------------------------------------------------------------------------
    # Hooks: WheelLeggedEnv calls these from its step and reset
    # ------------------------------------------------------------------------------------------
    def reset(self, ids):
        """Fresh aid state for the robots `ids`, just reset (their derived state refreshed)."""
        env = self.env
        self.wheel_air_time[ids] = 0.0
        self.stall_anchor[ids] = env.base_pos[ids, :2]     # the spawn point
        self.stall_timer[ids] = 0.0
        if self.climb_on:
            self.climb_best[ids] = self._ground_under_wheels(ids)

    def after_physics(self):
        """Per step, after the physics and before the rewards: the wheels' flight times, the stall timer."""
        contact, dt = self.env.wheel_contact, self.env.dt
        self.touchdown_air_time = np.where(contact, self.wheel_air_time, 0.0)
        self.wheel_air_time = np.where(contact, 0.0, self.wheel_air_time + dt)
        self._update_stall_timer()

    def after_rewards(self):
        """Per step, after the rewards: move the climb ratchet up once stairs_climb has paid this step."""
        if self.climb_on:
            self.climb_best = np.maximum(self.climb_best, self._ground_under_wheels())

    def stalled(self) -> np.ndarray:
        """Robots whose stall ends their episode at this step (all False with stall_time_s 0, the paper)."""
        t = self.env.cfg["termination"]["stall_time_s"]
        return self.stall_timer > t if t > 0 else np.zeros(self.env.num_envs, bool)

    def state_dict(self) -> dict:
        return {k: np.array(getattr(self, k)) for k in self.STATE_ARRAYS}

    def load_state_dict(self, d: dict) -> None:
        for k in self.STATE_ARRAYS:
            if k in d:
                getattr(self, k)[...] = np.asarray(d[k])

    # ------------------------------------------------------------------------------------------
    # Reward terms, not in Table III. Each returns the unweighted term (N,); the weight is in config.
    # ------------------------------------------------------------------------------------------
    def _reward_stairs_air_time(self):
        # Stepping aid, not in Table III (docs/choices.md; weight 0 = the paper): on stairs-up tiles,
        # while v_x is commanded, each touchdown pays its flight time above air_time_min, capped at
        # air_time_max (legged_gym's feet_air_time, positive part). A vertical riser needs a lifted wheel.
        r = self.env.cfg["rewards"]
        paid = np.clip(self.touchdown_air_time - r["air_time_min"], 0.0, r["air_time_max"] - r["air_time_min"])
        return paid.sum(1) * self._stepping_aid_on()

    def _reward_stairs_clearance(self):
        # Stepping aid, not in Table III (docs/choices.md; weight 0 = the paper): on stairs-up tiles,
        # while v_x is commanded, each wheel off the ground earns its height above the terrain under its
        # centre, up to clearance_max and divided by it (0..2 per robot): a riser h needs h of clearance.
        env, r = self.env, self.env.cfg["rewards"]
        h = env.wheel_pos_w[..., 2] - env.wheel_radius - self._wheel_ground()
        lifted = np.clip(h, 0.0, r["clearance_max"]) / r["clearance_max"] * ~env.wheel_contact
        return lifted.sum(1) * self._stepping_aid_on()

    def _reward_stairs_climb(self):
        # Stepping aid, not in Table III (docs/choices.md; weight 0 = the paper): on stairs-up tiles, while v_x
        # is commanded, the height (m) by which the ground under both wheels rises above its highest so far in
        # this episode (climb_best, a ratchet), per second; weight x dt x this = weight x metres climbed. A
        # climb pays once, whether or not the robot falls after it.
        gain = np.maximum(self._ground_under_wheels() - self.climb_best, 0.0)
        return gain / self.env.dt * self._stepping_aid_on()

    def _reward_stairs_hop_ref(self):
        # Stepping aid, not in Table III (docs/choices.md; weight 0 = the paper): a reference hop for a box
        # riser, as knee angles by the distance d from a wheel's front to the riser ahead of it (riser_distance):
        # crouch, extend, then tuck until the wheel is over the riser. Each wheel in a zone earns
        # exp(-((q_knee - q_ref) / hop_ref_sigma)^2) (0..2 per robot). Zones and angles come from a scripted
        # hop over the shipped teacher that lands on 12 cm box treads (docs/experiments.md).
        r = self.env.cfg["rewards"]
        d = self.riser_distance(r["hop_ref_lookahead"], r["hop_ref_min_rise"])
        ref = hop_reference(d, r["hop_ref_zones"], r["hop_ref_knee"])
        in_zone = ~np.isnan(ref)
        err = np.where(in_zone, self.env.joint_pos[:, KNEE] - np.nan_to_num(ref), 0.0)
        return (in_zone * np.exp(-np.square(err / r["hop_ref_sigma"]))).sum(1) * self._stepping_aid_on()

    def _reward_stall(self):
        # Not in Table III (weight 0 = the paper): 1 on the step a stall ends the episode (termination.stall_time_s),
        # so weight x dt is the penalty of one stall (legged_gym's termination term, for stalls only). Without it
        # a stall still pays stall_time_s of rewards before it ends, and a failed climb none.
        return self.stalled().astype(float)

    # ------------------------------------------------------------------------------------------
    # The reference hop, the terrain under and ahead of the wheels, the stall timer
    # ------------------------------------------------------------------------------------------
    def hop_ref_actions(self) -> np.ndarray:
        """(N, 8) actions of the reference hop (rewards.hop_ref_*) where the stepping aids are on: both knees at
        hop_reference of the leading wheel's riser distance (a symmetric hop), both hips at -knee / 2, which keeps
        the wheel under the hip (both links 0.22 m), plus the zone's hop_ref_lean; NaN elsewhere, and always for
        abad and wheels."""
        env = self.env
        r, scale = env.cfg["rewards"], env.cfg["control"]["leg_action_scale"]
        d = self.riser_distance(r["hop_ref_lookahead"], r["hop_ref_min_rise"]).min(1)
        q = np.where(self._stepping_aid_on(), hop_reference(d, r["hop_ref_zones"], r["hop_ref_knee"]), np.nan)
        lean = hop_reference(d, r["hop_ref_zones"], r["hop_ref_lean"])      # NaN q makes the hips NaN too
        out = np.full((env.num_envs, 8), np.nan)
        for knee, hip in zip(KNEE, HIP):
            out[:, knee] = (q - env.default_joint_pos[knee]) / scale
            out[:, hip] = (-q / 2 + lean - env.default_joint_pos[hip]) / scale
        return out

    def riser_distance(self, lookahead: float, min_rise: float) -> np.ndarray:
        """(N, 2) m from each wheel's front (centre + radius along the base heading) to the first terrain point
        ahead, within `lookahead`, that stands `min_rise` above the ground under the wheel's centre; the distance
        turns negative while the wheel's front is over the riser, down to -radius when its centre is; inf where none."""
        env = self.env
        yaw = env.base_yaw()
        fwd = np.stack([np.cos(yaw), np.sin(yaw)], axis=1)[:, None, None, :]          # (N, 1, 1, 2)
        w = env.wheel_pos_w[..., :2]                                                  # (N, 2, 2)
        ground = self._wheel_ground()                                                 # (N, 2)
        ahead = np.arange(-env.wheel_radius, lookahead + 1e-9, RISER_SAMPLE)          # m past the wheel's front
        pts = w[:, :, None, :] + (env.wheel_radius + ahead)[None, None, :, None] * fwd   # (N, 2, K, 2)
        rise = env.terrain.height_at(pts[..., 0], pts[..., 1]) - ground[..., None] > min_rise
        first = np.argmax(rise, axis=2)
        return np.where(rise.any(axis=2), ahead[first], np.inf)

    def _wheel_ground(self, ids=slice(None)) -> np.ndarray:
        """(n, 2) m, the terrain height under each wheel's centre (robots `ids`)."""
        w = self.env.wheel_pos_w[ids]
        return self.env.terrain.height_at(w[..., 0], w[..., 1])

    def _ground_under_wheels(self, ids=slice(None)) -> np.ndarray:
        """(n,) m, the lower of the terrain heights under the two wheels' centres: a wheel's centre is over a
        tread only once that wheel has climbed its riser."""
        return self._wheel_ground(ids).min(1)

    def _stepping_aid_on(self) -> np.ndarray:
        """Where the stepping aids pay: robots on their tiles (stairs-up, or all with stepping_aids_where:
        everywhere) told to drive (|v_x^cmd| > 0.1 m/s)."""
        return self.aid_tiles & (np.abs(self.env.commands[:, 0]) > 0.1)

    def _update_stall_timer(self):
        """Time since each robot's base last moved stall_distance while told to drive (|v_x^cmd| > 0.1 m/s).

        Not in the paper (stall_time_s 0 = off): in a stairs-practice stage, stopping in front of a riser
        keeps every reward but v_x tracking, and the policies learned to stop there rather than risk a
        fall (docs/experiments.md); ending the episode after a stall makes it cost what a fall costs.
        """
        env, t = self.env, self.env.cfg["termination"]
        if t["stall_time_s"] <= 0:    # off (the paper): no per-step work
            return
        dist = np.linalg.norm(env.base_pos[:, :2] - self.stall_anchor, axis=1)
        moved = dist >= t["stall_distance"]
        restart = moved | (np.abs(env.commands[:, 0]) <= 0.1)
        self.stall_anchor[restart] = env.base_pos[restart, :2]
        self.stall_timer = np.where(restart, 0.0, self.stall_timer + env.dt)
