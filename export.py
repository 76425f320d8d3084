"""Export for deployment (§IV-D): policy.pt (TorchScript: normalizer, student encoder, actor), policy.json (the spec
an outsider needs to run it in any MuJoCo) and robot_trained.xml (robot.xml as trained: the model to simulate).

    python evaluate.py CKPT --export DIR
"""
from __future__ import annotations

import copy
import hashlib
import json
import os

import numpy as np

# What each observation piece is, keyed by env.obs_layout names: (description, the MuJoCo quantity, scale key)
OBS_PIECES = {
    "ang_vel": ("base angular velocity in the base frame, rad/s", "qvel[3:6] of the free joint (MuJoCo gives it in "
                "the body frame; the imu_gyro sensor reads the same)", "ang_vel"),
    "projected_gravity": ("gravity unit vector in the base frame ((0, 0, -1) when upright)",
                          "R(qpos[3:7])^T @ (0, 0, -1), qpos[3:7] the base quaternion (w, x, y, z)", None),
    "commands": ("command: forward velocity v_x (m/s), yaw rate omega_z (rad/s)",
                 "v_x as commanded; omega_z the heading controller's output (see commands)", ("lin_vel_cmd", "ang_vel_cmd")),
    "leg_joint_pos": ("leg joint positions minus default_joint_pos, rad", "qpos of the joints listed", None),
    "joint_vel": ("joint velocities of all joints (wheels included), rad/s", "qvel of the joints listed", "joint_vel"),
    "last_actions": ("the policy's previous output after clipping to +-clip_actions (zeros at an episode start)",
                     "the last action", None),
}


def _sha1(path_or_bytes) -> str:
    data = path_or_bytes if isinstance(path_or_bytes, bytes) else open(path_or_bytes, "rb").read()
    return hashlib.sha1(data).hexdigest()


def trained_model_xml(cfg_env: dict) -> str:
    """robot.xml as the policy was trained: the wheel collision shape of env.sim.wheel_shape, the robot geoms'
    sliding friction and contact damping at their nominal values (the randomization's centre when it is off), and
    the physics time step. A ground plane is not included: add one (its friction is below the robot's: MuJoCo
    takes the larger of the two geoms')."""
    import mujoco
    import robot
    spec = robot.robot_spec(cfg_env["sim"]["wheel_shape"])
    spec.option.timestep = cfg_env["sim"]["dt"]
    r = cfg_env["randomization"]
    damp = float(robot.restitution_to_dampratio(np.array([r["nominal_restitution"]]))[0])
    for g in spec.geoms:
        g.friction = [r["nominal_friction"], g.friction[1], g.friction[2]]
        g.solref = [g.solref[0], damp]
    spec.compile()
    return spec.to_xml()


def policy_spec(cfg: dict, ckpt: dict, env, model_xml: str) -> dict:
    """Everything needed to run policy.pt elsewhere, read from the env and the checkpoint config."""
    import robot
    ec = cfg["env"]
    ctl, sc, cmd = ec["control"], ec["observation"]["scales"], ec["commands"]
    names = robot.JOINT_NAMES
    leg, wheel = [int(i) for i in robot.LEG], [int(i) for i in robot.WHEEL]
    pieces, offset = [], 0
    for name, size in env.obs_layout:
        if name not in OBS_PIECES:
            raise ValueError(f"export: export.py does not know observation piece {name!r}; update OBS_PIECES")
        desc, source, key = OBS_PIECES[name]
        scale = [1.0] * size if key is None else ([float(sc[k]) for k in key] if isinstance(key, tuple)
                                                  else [float(sc[key])] * size)
        piece = {"name": name, "offset": offset, "size": size, "scale": scale, "description": desc, "source": source}
        if name == "leg_joint_pos":
            piece["joints"] = [names[i] for i in leg]
            piece["subtract"] = [float(env.default_joint_pos[i]) for i in leg]
        if name == "joint_vel":
            piece["joints"] = list(names)
        pieces.append(piece)
        offset += size
    lanes = ec["terrain"]["stairs"] if ec["terrain"]["mode"] == "stairs" else {}
    commands = {
        "lin_vel_x_range_m_s": cmd["lin_vel_x"], "resample_time_s": cmd["resample_time_s"],
        "heading_command": bool(cmd["heading_command"]),
        "omega_z": ("omega_z = clip(heading_gain * wrap(heading - yaw), omega_z_clip[0], omega_z_clip[1]) every "
                    "control step, yaw the base's, wrap to [-pi, pi]" if cmd["heading_command"]
                    else "omega_z drawn from omega_z_clip directly"),
        "heading_gain_per_s": cmd["heading_gain"], "omega_z_clip_rad_s": cmd["ang_vel_z"],
        "heading_range_rad": cmd["heading"]}
    if lanes.get("lane_lin_vel_x") is not None or lanes.get("lane_heading") is not None:
        commands["on_stair_lanes"] = {"lin_vel_x_range_m_s": lanes["lane_lin_vel_x"] or cmd["lin_vel_x"],
                                      "heading_range_rad": lanes["lane_heading"] or cmd["heading"],
                                      "note": "the last training stage's stair lanes; the flat field beside them "
                                              "drove the ranges above"}
    rnd = ec["randomization"]
    return {
        "format_version": 2,
        "variant": ckpt["variant"], "iteration": int(ckpt.get("iteration", -1)),
        "input": {"name": "obs_history", "shape": [-1, env.history_len, env.num_obs], "dtype": "float32",
                  "history_len": env.history_len,
                  "history_order": "oldest first: obs_history[:, -1] is the current o_t, obs_history[:, 0] the "
                                   "oldest; at an episode start every row holds the first observation",
                  "normalization": "none needed: policy.pt contains the running-mean/std observation "
                                   f"normalizer (clip +-{cfg['policy']['obs_clip']}); feed o_t exactly as below",
                  "trained_with_observation_noise": bool(ec["observation"]["noise"]["enabled"])},
        "standup_actor": ({"tilt": float(cfg["policy"]["standup_actor_tilt"]),
                           "rule": "inside policy.pt: where |(projected_gravity x, y)| of o_t is above tilt or its z "
                                   "is above 0 (upside down), a second actor gives the action (getting up); elsewhere "
                                   "the actor that walks and climbs"}
                          if cfg["policy"]["standup_actor_tilt"] > 0 else None),
        "observation": {"size": env.num_obs, "pieces": pieces,
                        "value": "each entry is scale * (raw quantity - subtract)"},
        "output": {"name": "action", "shape": [-1, env.num_actions], "dtype": "float32",
                   "clip": float(ctl["clip_actions"]), "order": list(names),
                   "meaning": {names[i]: ("leg position target: q_target = default_joint_pos + "
                                          f"{ctl['leg_action_scale']} * clip(a) (rad)") for i in leg}
                   | {names[i]: f"wheel velocity target: qd_target = {ctl['wheel_action_scale']} * clip(a) (rad/s)"
                      for i in wheel}},
        "commands": commands,
        "joint_names": list(names),
        "default_joint_pos": dict(zip(names, [float(v) for v in env.default_joint_pos])),
        "action_scale": {"leg_rad": float(ctl["leg_action_scale"]), "wheel_rad_s": float(ctl["wheel_action_scale"])},
        "pd": {"kp": dict(zip(names, [float(v) for v in env.kp0])), "kd": dict(zip(names, [float(v) for v in env.kd0])),
               "law": "tau = motor_strength * clip(kp * (q_target - q) + kd * (qd_target - qd), -torque_limit, "
                      "torque_limit) into the joint's motor (ctrl), every physics step, targets held for the whole "
                      "control step; legs qd_target = 0, wheels kp = 0"},
        "torque_limit": dict(zip(names, [float(v) for v in env.torque_limit])),
        "rates": {"sim_dt_s": float(env.sim_dt), "decimation": int(env.decimation), "control_dt_s": float(env.dt),
                  "control_hz": round(1.0 / env.dt, 6), "sim_hz": round(1.0 / env.sim_dt, 6)},
        "robot": {"model": "robot_trained.xml", "model_sha1": _sha1(model_xml.encode()),
                  "from": "robot.xml", "robot_xml_sha1": ckpt.get("robot_sha1"),
                  "wheel_collision": ec["sim"]["wheel_shape"],
                  "trained_changes": "robot_trained.xml is robot.xml with the wheel geoms as "
                                     f"{ec['sim']['wheel_shape']}s of the wheel radius, the robot geoms' sliding "
                                     "friction and contact damping at their nominal values, the physics time step"},
        "nominal": {"friction": rnd["nominal_friction"], "restitution": rnd["nominal_restitution"],
                    "motor_strength": 1.0, "kp_factor": 1.0, "kd_factor": 1.0, "added_base_mass_kg": 0.0,
                    "trained_randomization": ({k: v for k, v in rnd.items() if isinstance(v, list)}
                                              if rnd["enabled"] else None)},
        "ground": {"friction": [0.1, 0.005, 0.0001], "solmix": 1e-6,
                   "why": "the training terrain's: MuJoCo takes the larger friction of two geoms and mixes their solref "
                          "by solmix, so the robot's nominal friction and contact damping govern every contact"},
        "spawn": {"keyframe": "home", "base_height_above_ground_m": float(env.nominal_height
                                                                          + ec["init"]["height_margin"]),
                  "joint_pos": "default_joint_pos (wheels 0)", "base_orientation": "upright, any yaw"},
    }


def deployed_module(agent):
    """nn.Module obs_history (B, H, num_obs) -> action (B, 8): normalizer, student encoder, actor, and where the
    checkpoint has one the stand-up actor on the rows tilted above policy.standup_actor_tilt (not in the paper)."""
    import torch
    from torch import nn
    from dynawm import switched_mean, tilted_rows

    class DeployedPolicy(nn.Module):
        def __init__(self, norm, encoder, actor, standup_actor, tilt):
            super().__init__()
            self.norm, self.encoder, self.actor, self.standup_actor = norm, encoder, actor, standup_actor
            self.tilt = tilt

        def forward(self, obs_history: torch.Tensor) -> torch.Tensor:
            h = self.norm(obs_history)
            # the current o_t is the newest history row (the env's contract: last row == obs)
            down = None if self.standup_actor is None else tilted_rows(obs_history[:, -1], self.tilt)   # raw o_t
            return switched_mean(self.actor, self.standup_actor, self.encoder(h), h[:, -1], down)

    return DeployedPolicy(copy.deepcopy(agent.obs_norm), copy.deepcopy(agent.student_encoder),
                          copy.deepcopy(agent.actor), copy.deepcopy(agent.standup_actor),
                          float(agent.standup_tilt)).cpu().float().eval()


def export_policy(cfg: dict, agent, ckpt: dict, env, out_dir: str) -> list:
    """DIR/policy.pt (TorchScript, CPU), DIR/policy.json and DIR/robot_trained.xml; `env` (any terrain) gives the
    layouts and actuation. Returns the file names."""
    import warnings
    import torch
    if agent.student_encoder is None:
        raise ValueError(f"method {agent.method!r} has no student encoder: its policy needs privileged input "
                         "and cannot be deployed")
    model_xml = trained_model_xml(cfg["env"])
    spec = policy_spec(cfg, ckpt, env, model_xml)
    module = deployed_module(agent)
    example = torch.zeros(1, env.history_len, env.num_obs)
    os.makedirs(out_dir, exist_ok=True)
    with warnings.catch_warnings():
        # torch 2.x marks TorchScript deprecated; it is still what libtorch/C++ deployments load
        warnings.simplefilter("ignore", DeprecationWarning)
        with torch.no_grad():
            traced = torch.jit.trace(module, example)
        traced.save(os.path.join(out_dir, "policy.pt"))
    with open(os.path.join(out_dir, "robot_trained.xml"), "w") as f:
        f.write(model_xml)
    with open(os.path.join(out_dir, "policy.json"), "w") as f:
        json.dump(spec, f, indent=1)
    return ["policy.pt", "policy.json", "robot_trained.xml"]


def export_checkpoint(path: str, out_dir: str, log=print) -> list:
    """evaluate.py --export: export_policy for the checkpoint at `path` (policy.pt, policy.json, robot_trained.xml)."""
    import evaluate
    cfg, agent, ckpt = evaluate.load_agent(path)
    c = copy.deepcopy(cfg["env"])
    c["terrain"]["mode"] = "flat"  # only the layouts and actuation are read; flat builds fastest
    env = evaluate.make_env(c, 1, 0, ckpt)
    try:
        files = export_policy(cfg, agent, ckpt, env, out_dir)
    except ValueError as e:
        raise evaluate.EvalError(str(e)) from None
    log(f"exported {out_dir}/: {', '.join(files)} ({ckpt['variant']}, input (B, {env.history_len}, {env.num_obs}) "
        f"-> action (B, {env.num_actions}))")
    return files
