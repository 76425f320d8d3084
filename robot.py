"""The robot: robot.xml, its joint order, and the model the policies are trained on (robot_spec).

Small vectorized frame helpers (base-frame rotation, yaw) and the restitution mapping live here too, so that the
environment, the stair aids and a deployment share one definition of the robot.
"""

from __future__ import annotations

import os

import mujoco
import numpy as np

ROBOT_XML = os.path.join(os.path.dirname(os.path.abspath(__file__)), "robot.xml")

JOINT_NAMES = ["abad_L", "hip_L", "knee_L", "wheel_L", "abad_R", "hip_R", "knee_R", "wheel_R"]
LEG = np.array([0, 1, 2, 4, 5, 6])    # position-controlled joints
WHEEL = np.array([3, 7])              # velocity-controlled joints
LEFT_LEG, RIGHT_LEG = np.array([0, 1, 2]), np.array([4, 5, 6])
HIP, KNEE = np.array([1, 5]), np.array([2, 6])
SENSOR_NAMES = (["imu_gyro", "imu_acc", "imu_quat", "imu_vel"]
                + [f"{j}_pos" for j in JOINT_NAMES] + [f"{j}_vel" for j in JOINT_NAMES]
                + [f"{j}_tau" for j in JOINT_NAMES])


# ----------------------------------------------------------------------------------------------
# Small math helpers, vectorized over robots.
# ----------------------------------------------------------------------------------------------
def quat_rotate_inverse(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate world vectors v (N, 3) into the frames of quaternions q (N, 4), w first."""
    w, u = q[:, :1], q[:, 1:]
    return v * (2 * w * w - 1) - np.cross(u, v) * 2 * w + u * 2 * np.sum(u * v, axis=1, keepdims=True)


def quat_from_euler(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(N, 4) quaternions, w first, of the rotations yaw (about z) after pitch (about y) after roll (about x)."""
    cr, sr, cp, sp = np.cos(roll / 2), np.sin(roll / 2), np.cos(pitch / 2), np.sin(pitch / 2)
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    return np.stack([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy], axis=1)


def yaw_of(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q.T
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def restitution_to_dampratio(e: np.ndarray) -> np.ndarray:
    """Damping ratio of MuJoCo's contact spring-damper for a robot restitution e (Table IV).

    MuJoCo has no restitution parameter. The paper trained in IsaacGym, whose default combines the two
    surfaces' restitutions by their average; with a terrain of restitution 0 the contact rebounds with
    e/2. A mass-spring-damper of damping ratio z rebounds with exp(-z pi / sqrt(1 - z^2)), so
    z = -ln(e/2) / sqrt(pi^2 + ln^2(e/2)); e = 0 gives a critically damped contact (z = 1).
    """
    le = np.log(np.clip(np.asarray(e) / 2, 1e-12, 0.5))
    return np.minimum(-le / np.sqrt(np.pi ** 2 + le ** 2), 1.0)


def robot_spec(wheel_shape: str) -> mujoco.MjSpec:
    """robot.xml as trained: with wheel_shape 'sphere' (env.sim.wheel_shape) each wheel's cylinder becomes a sphere of
    the same radius, which collides 1.3x faster with a height field and rolls the same on flat ground and treads."""
    spec = mujoco.MjSpec.from_file(ROBOT_XML)
    if wheel_shape == "sphere":
        for side in "LR":
            g = spec.geom(f"wheel_{side}")
            g.type = mujoco.mjtGeom.mjGEOM_SPHERE
            g.size = [g.size[0], 0, 0]
    elif wheel_shape != "cylinder":
        raise ValueError(f"env.sim.wheel_shape must be cylinder or sphere, got '{wheel_shape}'")
    return spec
