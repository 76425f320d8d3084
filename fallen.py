"""§IV-A's fallen starts: "the robot's initial base pose was randomized across four states—front, down, or lying on
either side—with an additional pose offset applied as perturbation."

Read as: on its front, on its back, on its left side, on its right side (docs/choices.md#fallen-starts). A fifth,
`upside_down` (wheels up), is not in the paper: a training config may add it to env.init.fallen_states, for the robots
that roll over while getting up; the stand-up test keeps the paper's four (report.PROTOCOL). env.py draws a
reset's start state here, poses the base, and lays the posed robot on the ground; a fall is then recoverable through
env.termination.down_time_s (env.WheelLeggedEnv._terminated).
"""
from __future__ import annotations

import numpy as np

from config import ConfigError
from robot import quat_from_euler

# (roll, pitch) of the base in rad, before the pose offset and the spawn yaw
FALLEN_STATES = {"front": (0.0, np.pi / 2), "back": (0.0, -np.pi / 2), "left": (-np.pi / 2, 0.0),
                 "right": (np.pi / 2, 0.0), "upside_down": (np.pi, 0.0)}
REACH = 0.7       # m: a lying robot's legs and wheels reach 0.6 m from its base; the ground under it is probed this far


def check_config(init: dict, termination: dict) -> None:
    """ConfigError, in one line, for fallen starts that cannot work."""
    bad = [st for st in init["fallen_states"] if st not in FALLEN_STATES]
    if bad or not init["fallen_states"]:
        raise ConfigError(f"env.init.fallen_states={init['fallen_states']!r}: expected a non-empty list of "
                          f"{', '.join(FALLEN_STATES)}")
    if init["fallen_prob"] > 0 and termination["down_time_s"] <= 0:
        raise ConfigError(f"env.init.fallen_prob={init['fallen_prob']} needs env.termination.down_time_s > 0: "
                          "a robot that starts lying down would be ended at its first step")


def draw_states(rng: np.random.Generator, init: dict, n: int) -> np.ndarray:
    """(n,) start states of n resets: -1 upright, else an index into init.fallen_states (uniform), with probability
    init.fallen_prob (§IV-A gives none). No draw at all at 0, so that upright-only configs keep their RNG stream."""
    if init["fallen_prob"] <= 0:
        return np.full(n, -1, np.int64)
    lying = rng.uniform(size=n) < init["fallen_prob"]
    which = rng.integers(0, len(init["fallen_states"]), n)
    return np.where(lying, which, -1)


def lying_quats(rng: np.random.Generator, init: dict, states: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(n, 4) base quaternions of the fallen `states` (indices into init.fallen_states) at spawn `yaw`, roll and pitch
    each perturbed by U(-fallen_offset, fallen_offset)."""
    rp = np.array([FALLEN_STATES[init["fallen_states"][k]] for k in states]).reshape(-1, 2)
    off = rng.uniform(-1, 1, (len(states), 2)) * init["fallen_offset"]
    return quat_from_euler(rp[:, 0] + off[:, 0], rp[:, 1] + off[:, 1], yaw)


def lay_on_ground(env, ids: np.ndarray, margin: float) -> None:
    """Shift the robots `ids` of `env` (posed and forwarded) up or down so that the lowest corner of their geoms'
    bounding boxes is `margin` above the highest ground within REACH of the base (each robot's own world): a lying
    robot starts touching nothing, and drops a little."""
    m, g = env.model, env.robot_geoms
    xmat = env._geom_xmat[ids][:, g].reshape(len(ids), len(g), 3, 3)
    xpos = env._geom_xpos[ids][:, g]
    centre, half = m.geom_aabb[g, :3], m.geom_aabb[g, 3:]
    z_low = xpos[..., 2] + np.einsum("ngj,gj->ng", xmat[:, :, 2, :], centre) \
        - np.einsum("ngj,gj->ng", np.abs(xmat[:, :, 2, :]), half)
    probe = np.linspace(-REACH, REACH, 15)
    gx, gy = np.meshgrid(probe, probe, indexing="ij")
    base = env._qpos[ids, 0:2]
    ground = env.ground_height(base[:, :1] + gx.ravel(), base[:, 1:] + gy.ravel(), ids).max(1)
    env._qpos[ids, 2] += ground + margin - z_low.min(1)
    env.batch.forward(ids=ids)
