"""The stair aids that are not in the paper: the environment side (StairAids) and the learner's action mix (HopAids);
with them the reference stand-up's tracking reward and action mix, aids of the same kind.

None of this is in the paper (docs/choices.md): in its config every aid term weighs 0, stall_time_s is 0 and
algorithm.hop_mix = hop_bc_coef = 0, and then the aids change nothing. Environment side: the stepping-aid rewards,
the reference hop and the stall termination; WheelLeggedEnv holds one StairAids (`env.aids`) and calls it at marked
points of its step and reset; the reward terms `_reward_<name>` here are weighted by env.rewards.scales like Table
III's. Learner side, at the end of the file: the reference-hop action mix and imitation step; DynaWM holds one
HopAids (`DynaWM.aids`). This file imports neither env.py nor dynawm.py: each side is handed the env or the agent.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from config import ConfigError
from robot import HIP, KNEE, LEG, WHEEL
from standup_ref import StandupReference

if TYPE_CHECKING:                       # type hints only: dynawm.py imports this file, and env.py needs no torch
    import torch
    from dynawm import Agent, Group, Rollout

RISER_SAMPLE = 0.01                     # m between the terrain samples of riser_distance


def tilted(g, tilt: float):
    """(...,) bool: projected gravity g (..., 3) tilted above `tilt`: |g_xy| > tilt, or upside down (g_z > 0), where
    |g_xy| is small again. On numpy arrays (the aids) and torch tensors alike (dynawm.tilted_rows, policy.pt)."""
    return (g[..., 0] ** 2 + g[..., 1] ** 2 > tilt ** 2) | (g[..., 2] > 0)


def lying_kind(g: np.ndarray) -> np.ndarray:
    """(N,) int: which way a robot lies, from projected gravity g (N, 3) in the base frame: gravity mostly along
    -x (0, on its back), +x (1, on its front), -y (2, its right side), +y (3, its left side), or upside down (4,
    g_z > 0): §IV-A's four lying states and a roll-over, for the self-imitation's fastest share per kind
    (algorithm.standup_sil_fastest)."""
    along_y = np.abs(g[:, 1]) > np.abs(g[:, 0])
    kind = 2 * along_y + (np.where(along_y, g[:, 1], g[:, 0]) > 0)
    return np.where(g[:, 2] > 0, 4, kind)


def contact_phase(since_touch: np.ndarray, times) -> np.ndarray:
    """Phase of the contact-cued reference hop (rewards.hop_ref_cue: contact) `since_touch` s after the leading wheel
    touched the riser (NaN: no touch): 0 crouch before times[0], 1 extension before times[1], 2 tuck after, -1 none."""
    t = np.nan_to_num(since_touch, nan=-1.0)
    return np.select([t < 0, t < times[0], t < times[1]], [-1, 0, 1], 2)


def distance_phase(d: np.ndarray, zones) -> np.ndarray:
    """Phase of the distance-cued reference hop at riser distances `d` (m, any shape): 0 crouch for
    zones[0] >= d > zones[1], 1 extension for zones[1] >= d > zones[2], 2 tuck for d <= zones[2], -1 outside the
    zones (no riser ahead, or too far)."""
    d0, d1, d2 = zones
    return np.select([(d <= d0) & (d > d1), (d <= d1) & (d > d2), d <= d2], [0, 1, 2], -1)


def phase_values(phase: np.ndarray, values) -> np.ndarray:
    """The per-phase `values` (crouch, extension, tuck) at `phase` (any shape, -1: NaN). `values` is one triple, or
    one triple per robot (N, 3) with phase (N,)."""
    v = np.asarray(values, float)
    i = np.maximum(phase, 0)
    picked = v[i] if v.ndim == 1 else np.take_along_axis(v, i[:, None], 1)[:, 0]
    return np.where(phase >= 0, picked, np.nan)


def phase_actions(phase: np.ndarray, knee, lean, wheel, default_joint_pos: np.ndarray, scale: float) -> np.ndarray:
    """(N, 8) actions of the reference hop at the robots' phases (N,): both knees at knee[phase], both hips at
    -knee / 2 (the wheel under the hip, both links 0.22 m) + lean[phase], both wheels at the action wheel[phase]
    (None, NaN or an empty `wheel`: NaN, the policy's); NaN for abad, and for every joint where phase is -1.
    knee, lean, wheel: one value per phase, or (N, 3) with one triple per robot (hop_probe.py's search)."""
    q = phase_values(phase, knee)
    hip = -q / 2 + phase_values(phase, lean)
    out = np.full((len(phase), 8), np.nan)
    for k, h in zip(KNEE, HIP):
        out[:, k] = (q - default_joint_pos[k]) / scale
        out[:, h] = (hip - default_joint_pos[h]) / scale
    if np.size(wheel):
        out[:, WHEEL] = phase_values(phase, wheel)[:, None]
    return out


class StairAids:
    """The stair aids of one WheelLeggedEnv, reading the env's state; per-robot state of their own below."""

    # checkpoint state (env.state_dict); absent from checkpoints older than the aids: each keeps its reset value
    STATE_ARRAYS = ("wheel_air_time", "stall_anchor", "stall_timer", "climb_best", "since_touch", "touch_ground",
                    "since_landing")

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
        # the stall rule watches the robots that have stairs to stop in front of: not the flat field's in stairs mode
        self.stall_watched = env.on_lane if env.terrain.mode == "stairs" else np.ones(N, bool)
        # a term weighted 0 is not computed (env.reward_terms): keep the climb_best ratchet only while it pays
        self.climb_on = cfg["rewards"]["scales"]["stairs_climb"] != 0.0
        self.wheel_air_time = np.zeros((N, 2))      # s each wheel has been off the ground, 0 in contact
        self.touchdown_air_time = np.zeros((N, 2))  # s of flight that ended at this step (0 if none)
        self.climb_best = np.zeros(N)               # m, highest ground under both wheels this episode (stairs_climb)
        self.stall_anchor = np.zeros((N, 2))        # m, base xy where the robot last moved stall_distance
        self.stall_timer = np.zeros(N)              # s since then
        cue = cfg["rewards"]["hop_ref_cue"]
        if cue not in ("distance", "contact"):
            raise ConfigError(f"env.rewards.hop_ref_cue must be distance or contact, got '{cue}'")
        self.contact_cue = cue == "contact"
        if len(cfg["rewards"]["hop_ref_wheel"]) not in (0, 3):
            raise ConfigError("env.rewards.hop_ref_wheel must be [] (the policy's wheels) or one wheel action (or "
                              f"null) per phase, 3 values, got {cfg['rewards']['hop_ref_wheel']}")
        self.since_touch = np.full(N, np.nan)       # s since the leading wheel touched a riser (contact cue), NaN: none
        self.touch_ground = np.zeros(N)             # m, the lower of the grounds under the wheels' centres at the touch
        self.since_landing = np.full(N, np.nan)     # s since the contact hop landed (its brake), NaN: none
        # the reference stand-up that standup_track follows (loaded only while the term weighs something)
        self.standup = StandupReference(cfg["rewards"]["standup_track_ref"], list(cfg["init"]["fallen_states"]),
                                        key="env.rewards.standup_track_ref") \
            if cfg["rewards"]["scales"]["standup_track"] != 0.0 else None

    # ------------------------------------------------------------------------------------------
    # Hooks: WheelLeggedEnv calls these from its step and reset
    # ------------------------------------------------------------------------------------------
    def reset(self, ids):
        """Fresh aid state for the robots `ids`, just reset (their derived state refreshed)."""
        env = self.env
        self.wheel_air_time[ids] = 0.0
        self.stall_anchor[ids] = env.base_pos[ids, :2]     # the spawn point
        self.stall_timer[ids] = 0.0
        self.since_touch[ids] = np.nan
        self.since_landing[ids] = np.nan
        if self.climb_on:
            self.climb_best[ids] = self._ground_under_wheels(ids)

    def after_physics(self):
        """Per step, after the physics and before the rewards: the wheels' flight times, the stall timer."""
        contact, dt = self.env.wheel_contact, self.env.dt
        self.touchdown_air_time = np.where(contact, self.wheel_air_time, 0.0)
        self.wheel_air_time = np.where(contact, 0.0, self.wheel_air_time + dt)
        self._update_stall_timer()
        if self.contact_cue:
            self._update_touch()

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
        ref = phase_values(self._hop_phase(per_wheel=True), r["hop_ref_knee"])
        in_zone = ~np.isnan(ref)
        err = np.where(in_zone, self.env.joint_pos[:, KNEE] - np.nan_to_num(ref), 0.0)
        return (in_zone * np.exp(-np.square(err / r["hop_ref_sigma"]))).sum(1) * self._stepping_aid_on()

    def _reward_standup_track(self):
        # Not in Table III (weight 0 = the paper): a tracking reward for the reference stand-up (standup_ref.py), as
        # DeepMimic's pose reward, so that PPO learns the motion on the robot's own states rather than the mix's.
        # While a lying-start robot's motion plays, exp(-mean over the six leg joints of (q - q_ref)^2 / sigma^2),
        # q_ref the position target of the keyframe its action of this step was taken at; 0 elsewhere.
        env, r = self.env, self.env.cfg["rewards"]
        ref = self.standup.actions_for(env.start_state, np.maximum(env.episode_step - 1, 0), env.stood_up)
        q_ref = env.default_joint_pos[LEG] + env.cfg["control"]["leg_action_scale"] * ref[:, LEG]
        err = np.mean(np.square(env.joint_pos[:, LEG] - q_ref), axis=1) / r["standup_track_sigma"] ** 2
        return np.where(np.isnan(err), 0.0, np.exp(-np.nan_to_num(err)))

    def _reward_stall(self):
        # Not in Table III (weight 0 = the paper): 1 on the step a stall ends the episode (termination.stall_time_s),
        # so weight x dt is the penalty of one stall (legged_gym's termination term, for stalls only). Without it
        # a stall still pays stall_time_s of rewards before it ends, and a failed climb none.
        return self.stalled().astype(float)

    # ------------------------------------------------------------------------------------------
    # The reference hop, the terrain under and ahead of the wheels, the stall timer
    # ------------------------------------------------------------------------------------------
    def hop_ref_actions(self) -> np.ndarray:
        """(N, 8) actions of the reference hop (rewards.hop_ref_*) where the stepping aids are on: phase_actions at
        the leading wheel's phase (a symmetric hop), the wheels at hop_ref_wheel where it is set; after a contact
        hop's landing, for hop_ref_brake_s, the wheels at hop_ref_brake_wheel (the legs the policy's); NaN elsewhere,
        and always for abad."""
        env = self.env
        r = env.cfg["rewards"]
        on = self._stepping_aid_on()
        phase = np.where(on, self._hop_phase(per_wheel=False), -1)
        out = phase_actions(phase, r["hop_ref_knee"], r["hop_ref_lean"], r["hop_ref_wheel"], env.default_joint_pos,
                            env.cfg["control"]["leg_action_scale"])
        out[np.ix_(on & (phase < 0) & np.isfinite(self.since_landing), WHEEL)] = r["hop_ref_brake_wheel"]
        return out

    def _update_touch(self):
        """Contact cue: the time since the leading wheel's front touched a riser (within hop_ref_touch of its face),
        the clock of the hop's phases. It ends once both wheels' centres stand hop_ref_min_rise above the ground of
        the touch (the hop has landed on the tread, where the next riser may already be within the lookahead), when
        no riser is within the lookahead any more (the robot backed off, or passed it), or 1 s into the tuck.
        A landing starts the brake's clock (since_landing), which runs hop_ref_brake_s or until the next touch."""
        r, dt = self.env.cfg["rewards"], self.env.dt
        d = self.riser_distance(r["hop_ref_lookahead"], r["hop_ref_min_rise"]).min(1)
        ground = self._ground_under_wheels()
        touch = np.isnan(self.since_touch) & (d <= r["hop_ref_touch"])
        self.touch_ground = np.where(touch, ground, self.touch_ground)
        t = np.where(np.isnan(self.since_touch), np.where(touch, 0.0, np.nan), self.since_touch + dt)
        landed = np.isfinite(t) & (ground > self.touch_ground + r["hop_ref_min_rise"])
        over = ~np.isfinite(d) | landed | (t > r["hop_ref_times"][1] + 1.0)
        self.since_touch = np.where(over, np.nan, t)
        brake = np.where(landed, 0.0, self.since_landing + dt)
        self.since_landing = np.where(touch | ~(brake < r["hop_ref_brake_s"]), np.nan, brake)

    def _hop_phase(self, per_wheel: bool) -> np.ndarray:
        """The reference hop's phase (-1 none, 0 crouch, 1 extension, 2 tuck) of each wheel (N, 2) or each robot
        (N,): by the riser distance in hop_ref_zones (a robot's: its nearer wheel's), or with the contact cue by
        the time since the touch (the same for both wheels; _update_touch has read the riser distance)."""
        r = self.env.cfg["rewards"]
        if not self.contact_cue:
            d = self.riser_distance(r["hop_ref_lookahead"], r["hop_ref_min_rise"])
            return distance_phase(d if per_wheel else d.min(1), r["hop_ref_zones"])
        phase = contact_phase(self.since_touch, r["hop_ref_times"])
        return np.repeat(phase[:, None], 2, 1) if per_wheel else phase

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
        rise = env.ground_height(pts[..., 0], pts[..., 1]) - ground[..., None] > min_rise
        first = np.argmax(rise, axis=2)
        return np.where(rise.any(axis=2), ahead[first], np.inf)

    def _wheel_ground(self, ids=slice(None)) -> np.ndarray:
        """(n, 2) m, the terrain height under each wheel's centre (robots `ids`)."""
        w = self.env.wheel_pos_w[ids]
        return self.env.ground_height(w[..., 0], w[..., 1], ids)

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
        # a robot told to stand, one down (lying is the down rule's: termination.down_time_s) and the flat field's
        # (told to stand or to turn on the spot, they were ended as stalled) restart the timer
        restart = moved | (np.abs(env.commands[:, 0]) <= 0.1) | ~self.stall_watched | env.down
        self.stall_anchor[restart] = env.base_pos[restart, :2]
        self.stall_timer = np.where(restart, 0.0, self.stall_timer + env.dt)


# ----------------------------------------------------------------------------------------------
# Learner side: the reference-hop action mix and imitation step (docs/choices.md). Idle at the defaults, the
# paper's (algorithm.hop_mix = hop_bc_coef = 0). DynaWM calls them at two points: HopAids.execute in collect (the
# action the robots execute) and HopAids.imitation_step in update, after the PPO step. torch is imported where it
# is used, since env.py imports this file and the environment needs no torch.
# ----------------------------------------------------------------------------------------------
def hop_bc_loss(mean: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """Mean of (mean - ref)^2 over the entries where the reference is defined (not NaN); 0 where none is.
    Not in the paper: a behaviour-cloning pull toward env.hop_ref_actions (algorithm.hop_bc_coef)."""
    import torch
    valid = ~torch.isnan(ref)
    gap = torch.where(valid, mean - torch.nan_to_num(ref), torch.zeros_like(mean))
    return gap.square().sum() / valid.sum().clamp(min=1)


def hop_anchor_loss(mean: torch.Tensor, ref: torch.Tensor, old_mean: torch.Tensor) -> torch.Tensor:
    """Mean of (mean - old_mean)^2 over the entries where the reference is NaN (every action of a row outside its
    zones, the wheels and abads inside them); 0 where there are none. Not in the paper (algorithm.hop_bc_anchor
    weighs it): holds the rest of the policy at the rollout's own mean, so that imitating the hop changes the legs
    in the hop and nothing else (docs/choices.md)."""
    import torch
    free = torch.isnan(ref)
    gap = torch.where(free, mean - old_mean, torch.zeros_like(mean))
    return gap.square().sum() / free.sum().clamp(min=1)


def hop_mix_weight(alg: dict, iteration: int, key: str = "hop_mix") -> float:
    """Not in the paper: the weight β_mix of the reference-hop action mix (algorithm.hop_mix) at `iteration`:
    hop_mix up to hop_mix_iterations[0], then linearly down to 0 at hop_mix_iterations[1]. The iterations are
    absolute, so a resumed run continues the schedule where it stood. key="standup_mix": the same for the reference
    stand-up's mix (algorithm.standup_mix, standup_mix_iterations; standup_ref.py)."""
    beta0, span = alg[key], alg[f"{key}_iterations"]
    if not (isinstance(span, (list, tuple)) and len(span) == 2):
        raise ValueError(f"algorithm.{key}_iterations must be [start, end], got {span!r}")
    start, end = span
    if isinstance(beta0, bool) or not isinstance(beta0, (int, float)) or not 0.0 <= beta0 <= 1.0:
        raise ValueError(f"algorithm.{key} must be in [0, 1], got {beta0!r}")
    if start > end:
        raise ValueError(f"algorithm.{key}_iterations must be [start, end] with start <= end, got {[start, end]}")
    if beta0 == 0.0 or iteration >= end:
        return 0.0
    if iteration <= start:
        return beta0
    return beta0 * (end - iteration) / (end - start)


class HopMixAnneal:
    """Not in the paper: β_mix through training, with an optional gate on the climb (algorithm.hop_mix_gate).

    Ungated (hop_mix_gate = 0): hop_mix_weight of the iteration. Gated: after hop_mix_iterations[0], an iteration
    whose running climb is below hop_mix_gate times the best running climb since then holds β_mix (it is `held`,
    and the anneal goes on one iteration later), so that the policy takes the hop over at the pace it can
    (docs/experiments.md#stairs-schedule: a linear anneal lost the hop). The running climb is an EMA of
    metrics.csv's stairs_climbed (the fraction of its flight a lane robot passed, per ended episode). Its state
    (state_dict) goes into the checkpoint, so that a resumed run gates as an uninterrupted one. key="standup_mix":
    the reference stand-up's β (algorithm.standup_mix, _iterations, _gate), gated on metrics.csv's fallen_stood_up.
    """

    EMA = 0.05                          # weight of one iteration's stairs_climbed: a mean over about 20 iterations

    def __init__(self, key: str = "hop_mix"):
        self.key = key
        self.held = 0                   # iterations the gate held β_mix
        self.ema = None                 # running stairs_climbed (None before any lane episode ended)
        self.best = None                # its best since the anneal began

    def weight(self, alg: dict, iteration: int) -> float:
        """β_mix for `iteration`; call once per iteration, in order (gated, it may hold the anneal)."""
        k = self.key
        gate, start = alg[f"{k}_gate"], alg[f"{k}_iterations"][0]      # gate in [0, 1]: config.BOUNDS
        if gate and iteration > start and self.ema is not None:
            self.best = self.ema if self.best is None else max(self.best, self.ema)
            if self.ema < gate * self.best:
                self.held += 1
        return hop_mix_weight(alg, iteration - self.held, k)

    def observe(self, value) -> None:
        """Take an iteration's stairs_climbed (standup_mix: fallen_stood_up); '' or None when no such episode
        ended: no change."""
        if value in ("", None):
            return
        x = float(value)
        self.ema = x if self.ema is None else (1 - self.EMA) * self.ema + self.EMA * x

    def state_dict(self) -> dict:
        return {"held": self.held, "ema": self.ema, "best": self.best}

    def load_state_dict(self, state: dict) -> None:
        self.held, self.ema, self.best = int(state["held"]), state["ema"], state["best"]


class HopAids:
    """Not in the paper: the action mix and the imitation step toward env.hop_ref_actions; the reference
    stand-up's action mix and imitation term (standup_ref.py, standup_term in DynaWM's PPO step).

    execute (in collect): where the reference hop is defined, the robots execute (1 - mix)·a + mix·a_ref, a part of
    the environment for PPO: the buffer keeps the policy's own a_t. imitation_step (in update, hop_bc_coef > 0):
    a step of its own optimizer 'hop_bc' toward the reference on the teachers' rows; its references are stored in
    buf.ref_actions during collect.
    """

    def __init__(self, agent: Agent, alg: dict, step, is_student: torch.Tensor = None):
        self.agent, self.alg, self.step = agent, alg, step       # step: DynaWM._step
        self.imitates = bool(alg["hop_bc_coef"])
        self.imitates_standup = bool(alg["standup_bc_coef"])
        self.standup = None                                      # (fallen states, StandupReference), when played
        self._held_eps, self._held_age = None, None              # exploration_noise's, per rollout
        self.is_student = is_student                             # DynaWM's group mask (standup_sil_coef)
        self.memory = None                                       # StandupMemory, made at the first step it sees

    def lying_down(self, env) -> np.ndarray:
        """(N,) the robots the stand-up aids treat as down: env.down, and with algorithm.standup_aid_tilt > 0 tilted
        above it too (`tilted`), so that a climber whose base touches a riser's nosing is left alone."""
        tilt = self.alg["standup_aid_tilt"]
        if tilt <= 0:
            return env.down
        return env.down & tilted(env.projected_gravity, tilt)

    def row_log_std(self, env, buf: Rollout, t: int, log_std: torch.Tensor) -> torch.Tensor:
        """log σ of the rollout's action sample at step t: the actor's (the paper), or with
        algorithm.standup_std_scale k > 1, log σ + log k for a robot that is down (lying_down), kept in buf.std_offset
        so that PPO's log-probabilities are those of the distribution sampled. The legs' stand-up motions lie about 4
        action units from the default pose, a walking policy's σ about 0.5 (docs/experiments.md#standup-amplitude)."""
        import torch
        k = self.alg["standup_std_scale"]
        if k == 1.0:
            return log_std
        if buf.std_offset is None:
            buf.std_offset = torch.zeros(*buf.log_prob.shape, 1, device=log_std.device)
        lying = torch.from_numpy(self.lying_down(env)).to(log_std.device).float()
        buf.std_offset[t] = lying[:, None] * float(np.log(k))
        return log_std + buf.std_offset[t]

    def exploration_noise(self, env, like: torch.Tensor, t: int) -> torch.Tensor:
        """ε of the rollout's action sample a = μ + σ·ε at step t: i.i.d. N(0, 1) per step (the paper). With
        algorithm.standup_noise_hold_s > 0 a robot that is down (lying_down) keeps its ε that long before a new
        draw, so that its exploration holds coordinated targets, as a stand-up needs and per-step noise filtered by
        the PD law does not give (docs/experiments.md#getting-up). Drawn afresh at each rollout's start, so a
        resume continues exactly; PPO's log-probability stays the Gaussian's of the action taken."""
        import torch
        eps = torch.randn_like(like)
        hold_s = self.alg["standup_noise_hold_s"]
        hold = int(round(hold_s / env.dt)) if hold_s > 0 else 0
        if hold <= 1:
            return eps
        if t == 0 or self._held_eps is None:
            self._held_eps, self._held_age = eps.clone(), np.zeros(len(eps), np.int64)
        redraw = ~self.lying_down(env) | (self._held_age >= hold)
        r = torch.from_numpy(redraw).to(eps.device)
        self._held_eps[r] = eps[r]
        self._held_age = np.where(redraw, 1, self._held_age + 1)
        return self._held_eps.clone()

    def imitation_params(self, ppo_params: list) -> list:
        """The imitation step's networks: the PPO step's, or with hop_bc_actor_only the actor θ and std alone, so
        that θᵗ, and with it the critic's input and the students' target zᵗ, stays with the paper's losses."""
        return list(self.agent.actor.parameters() if self.alg["hop_bc_actor_only"] else ppo_params)

    def execute(self, env, buf: Rollout, t: int, action: torch.Tensor, mix: float,
                standup_mix: float = 0.0) -> torch.Tensor:
        """The action the robots execute at step t: `action`, mixed with the reference hop where it is defined when
        mix > 0, and with the reference stand-up where it plays when standup_mix > 0 (standup_ref.py); stores the
        references of the state the action is taken in (buf.ref_actions, buf.standup_refs) for the imitation step."""
        import torch
        if self.alg["standup_sil_coef"]:
            self._remember(env, buf, t)
        if self.imitates and buf.ref_actions is None:
            buf.ref_actions = torch.full(buf.actions.shape, float("nan"), device=action.device)
        if self.imitates_standup and buf.standup_refs is None:
            buf.standup_refs = torch.full(buf.actions.shape, float("nan"), device=action.device)
        executed = action
        if buf.ref_actions is not None or mix:
            ref = torch.as_tensor(env.hop_ref_actions(), device=action.device).float()
            if buf.ref_actions is not None:
                buf.ref_actions[t] = ref
            if mix:
                executed = torch.where(torch.isnan(ref), action, (1 - mix) * action + mix * ref)
        if buf.standup_refs is not None or standup_mix:
            ref = torch.as_tensor(self._standup(env).actions_for(env.start_state, env.episode_step, env.stood_up),
                                  device=action.device).float()
            if buf.standup_refs is not None:     # imitated only while clearly lying (algorithm.standup_bc_tilt)
                lying = torch.as_tensor(tilted(env.projected_gravity, self.alg["standup_bc_tilt"]),
                                        device=action.device)
                buf.standup_refs[t] = torch.where(lying[:, None], ref, torch.full_like(ref, float("nan")))
            if standup_mix:
                executed = torch.where(torch.isnan(ref), executed, (1 - standup_mix) * executed + standup_mix * ref)
        return executed

    def _remember(self, env, buf: Rollout, t: int) -> None:
        """Step t's rows into the self-imitation memory (algorithm.standup_sil_coef; standup_sil.py)."""
        if self.memory is None:
            from standup_sil import StandupMemory       # torch at import: env.py imports this file without it
            window = max(1, int(round(self.alg["standup_sil_window_s"] / env.dt)))
            max_len = int(round(self.alg["standup_sil_max_s"] / env.dt))
            self.memory = StandupMemory(env.num_envs, window, self.alg["standup_sil_capacity"], self.is_student,
                                        max_len, self.alg["standup_sil_fastest"])
        self.memory.observe(env.is_upright(), env.episode_step == 0, self.lying_down(env),
                            {"obs": buf.obs[t], "priv": buf.priv[t], "hist": buf.hist[t], "actions": buf.actions[t],
                             "down": None if buf.down is None else buf.down[t]},
                            kind=lying_kind(env.projected_gravity) if self.alg["standup_sil_fastest"] < 1 else None)

    def _standup(self, env) -> StandupReference:
        """The reference stand-up for env's lying states (loaded once per list of states)."""
        states = tuple(env.cfg["init"]["fallen_states"])
        if self.standup is None or self.standup[0] != states:
            blend = int(round(self.alg["standup_blend_s"] / env.dt))
            self.standup = (states, StandupReference(self.alg["standup_ref"], list(states), blend))
        return self.standup[1]

    def imitation_step(self, mb_t: Group) -> dict:
        """Imitate the reference hop where it is defined, a step of its own optimizer at a fixed rate, so that the KL
        schedule of the PPO step does not brake it; with hop_bc_anchor, every other entry is held at the rollout's
        mean (pre-update). Teacher rows only: the teacher sees the riser in its height scan; a student's zˢ does not
        show the distance to it, and imitating there pulled the actor into the crouch everywhere (every robot fell
        in 0.4 s). Idle (hop_bc_coef = 0, or no teacher rows): nothing."""
        if not self.imitates or not len(mb_t):
            return {}
        ag, alg, out = self.agent, self.alg, {}
        mean = ag.mean_action(ag.policy_latent(mb_t.priv, mb_t.hist), mb_t.obs, mb_t.down)
        L_hop_bc = hop_bc_loss(mean, mb_t.ref_actions)
        L_imitate = L_hop_bc
        if alg["hop_bc_anchor"]:
            out["loss_hop_anchor"] = hop_anchor_loss(mean, mb_t.ref_actions, mb_t.mean)
            L_imitate = L_imitate + alg["hop_bc_anchor"] * out["loss_hop_anchor"]
        self.step("hop_bc", "loss_hop_bc", alg["hop_bc_coef"] * L_imitate)
        return {"loss_hop_bc": L_hop_bc.item(), **{tag: L.item() for tag, L in out.items()}}

    def standup_term(self, mean_t: torch.Tensor, mb_t: Group) -> tuple:
        """The reference stand-up's imitation as a term of the PPO step's loss (algorithm.standup_bc_coef): (weighted
        term, logs) on the teachers' rows `mean_t` (the actor's means) where mb_t.standup_refs is defined; plus the
        self-imitation of the memory's stand-ups (algorithm.standup_sil_coef, self_imitation_loss); (0, {}) when
        off. In the PPO step, not a step of its own: Adam moves every weight by about its rate whatever the
        gradient's size, and an own step moved the upright actions enough that every robot fell
        (docs/experiments.md#reference-standup); inside the PPO step, the KL schedule brakes it too."""
        term, logs = 0.0, {}
        if self.imitates_standup and len(mb_t):
            L = hop_bc_loss(mean_t, mb_t.standup_refs)
            term, logs = self.alg["standup_bc_coef"] * L, {"loss_standup_bc": L.item()}
        if self.alg["standup_sil_coef"] and self.memory is not None:
            L_sil = self.self_imitation_loss(mean_t.device)
            if L_sil is not None:
                term = term + self.alg["standup_sil_coef"] * L_sil
                m = self.memory
                logs.update(loss_standup_sil=L_sil.item(), standup_sil_rows=float(m.size),
                            standup_sil_kept=m.segments / max(1, m.segments + m.too_slow))
        return term, logs

    def self_imitation_loss(self, device):
        """L_sil: the mean squared gap between the actor's means and the sampled actions on a draw of
        algorithm.standup_sil_batch rows of the stand-up memory (standup_sil.py); a teacher's row acts on E_θᵗ(s), a
        student's on its detached zˢ, as in the PPO step. With a stand-up actor (policy.standup_actor_tilt) only
        its rows are imitated, by it alone. None while the memory is empty (or holds none of those rows)."""
        import torch
        mb = self.memory.sample(self.alg["standup_sil_batch"], device)
        if mb is None:
            return None
        ag, st = self.agent, mb["is_student"]
        z = ag.policy_latent(mb.get("priv"), mb.get("hist"))
        if st.any():
            z = torch.where(st[:, None], ag.student_encoder(mb["hist"]).detach(), z)
        if ag.standup_actor is None:
            return (ag.actor(z, mb["obs"]) - mb["actions"]).square().mean()
        down = mb["down"]
        if not down.any():
            return None
        return (ag.standup_actor(z[down].detach(), mb["obs"][down]) - mb["actions"][down]).square().mean()
