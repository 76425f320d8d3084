"""Table III's reward terms as small named functions (legged_gym): each `_reward_<name>` returns the unweighted term (N,)
of every robot from the environment's state; the weight is in config.yaml (env.rewards.scales), and env.step pays
weight x term x dt. WheelLeggedEnv (env.py) inherits them; the stair aids' terms, not in the paper, are StairAids'.
"""
from __future__ import annotations

import numpy as np

from robot import HIP, LEFT_LEG, LEG, RIGHT_LEG


class TableIIIRewards:
    """Table III, read from the attributes WheelLeggedEnv keeps current (base_lin_vel, joint_pos, torques, ...)."""

    def _reward_tracking_lin_vel(self):
        # v_xy in the base frame against (v_x^cmd, 0): a wheeled biped cannot strafe, so the lateral
        # command of Table IV's v_xy is fixed at 0 and lateral slip is penalized by this term.
        err = np.square(self.base_lin_vel[:, 0] - self.commands[:, 0]) + np.square(self.base_lin_vel[:, 1])
        return np.exp(-self.cfg["rewards"]["tracking_coef"] * err)

    def _reward_tracking_ang_vel(self):
        return np.exp(-self.cfg["rewards"]["tracking_coef"] * np.square(self.base_ang_vel[:, 2] - self.commands[:, 1]))

    def _reward_orientation(self):
        tilt = np.linalg.norm(self.projected_gravity[:, :2], axis=1)     # ||g_xy||_2, not squared (Table III)
        # Table III's term is small again upside down, where a robot that fell pays less than on its side; not in
        # the paper (env.rewards.orientation_past_horizontal): 2 - ||g_xy|| there, growing with the angle to 180 deg
        if self.cfg["rewards"]["orientation_past_horizontal"]:
            tilt = np.where(self.projected_gravity[:, 2] > 0, 2.0 - tilt, tilt)
        return tilt

    def _reward_torques(self):
        return np.sum(np.square(self.torques), axis=1)

    def _reward_dof_acc(self):
        return np.sum(np.square((self.joint_vel - self.last_joint_vel) / self.dt), axis=1)

    def _reward_action_rate(self):
        return np.sum(np.square(self.actions - self.last_actions), axis=1)

    def _reward_action_smoothness(self):
        return np.sum(np.square(self.actions - 2 * self.last_actions + self.last_last_actions), axis=1)

    def _reward_feet_distance(self):
        gap = np.abs(self.wheel_pos_b[:, 0, 1] - self.wheel_pos_b[:, 1, 1])
        return np.abs(gap - self.cfg["rewards"]["feet_distance_target"])

    def _reward_no_fly(self):
        # Table III: n^nf "counts total wheel lift-off events"; as written, we count the wheels that
        # are off the ground at this step (0, 1 or 2), so a longer flight costs more.
        return np.sum(~self.wheel_contact, axis=1).astype(np.float64)

    def _reward_joint_pos_bias(self):
        return np.linalg.norm(self.joint_pos[:, LEG] - self.default_joint_pos[LEG], axis=1)

    def _reward_leg_pos_bias(self):
        # both legs share sign conventions (robot.xml), so q_left - q_right is zero for a symmetric pose
        return np.linalg.norm(self.joint_pos[:, LEFT_LEG] - self.joint_pos[:, RIGHT_LEG], axis=1)

    def _reward_hip_rate(self):
        # Table III gives this term a positive weight (+0.1), which rewards hip angles above 0.05 rad;
        # implemented as written.
        return np.linalg.norm(np.maximum(0.0, self.joint_pos[:, HIP] - self.cfg["rewards"]["hip_rate_threshold"]), axis=1)
