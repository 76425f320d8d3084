"""The deployment spec is enough: from policy.json, policy.pt and robot_trained.xml alone, in plain MuJoCo (no env.py,
no code of this project), the exported stair policy stands and drives forward on flat ground."""
import json
import os
import subprocess
import sys

import mujoco
import numpy as np
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CKPT = os.path.join(ROOT, "checkpoints", "dynawm-hop.pt")


def rotate_into_base(q, v):
    """v (world) in the frame of the unit quaternion q = (w, x, y, z)."""
    w, u = q[0], q[1:]
    return v * (2 * w * w - 1) - np.cross(u, v) * 2 * w + u * 2 * np.dot(u, v)


def test_policy_json_alone_drives_the_robot_in_plain_mujoco(tmp_path):
    r = subprocess.run([sys.executable, os.path.join(ROOT, "evaluate.py"), CKPT, "--export", str(tmp_path)],
                       capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    spec = json.loads((tmp_path / "policy.json").read_text())
    policy = torch.jit.load(str(tmp_path / "policy.pt"))

    ms = mujoco.MjSpec.from_file(str(tmp_path / spec["robot"]["model"]))
    g = ms.worldbody.add_geom()
    g.type, g.size, g.contype, g.conaffinity = mujoco.mjtGeom.mjGEOM_PLANE, [0, 0, 1], 0, 1
    g.friction, g.solmix = spec["ground"]["friction"], spec["ground"]["solmix"]
    m = ms.compile()
    assert m.opt.timestep == spec["rates"]["sim_dt_s"]
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key(spec["spawn"]["keyframe"]).id)
    d.qpos[2] = spec["spawn"]["base_height_above_ground_m"]
    names = spec["joint_names"]
    qadr = {n: m.joint(n).qposadr[0] for n in names}
    vadr = {n: m.joint(n).dofadr[0] for n in names}
    act = {n: m.actuator(n).id for n in names}
    for n in names:
        d.qpos[qadr[n]] = spec["default_joint_pos"][n] if not n.startswith("wheel") else 0.0
    mujoco.mj_forward(m, d)

    cmd = spec["commands"]
    v_x, heading = 0.5, 0.0                       # inside the trained ranges
    assert cmd["lin_vel_x_range_m_s"][0] <= v_x <= cmd["lin_vel_x_range_m_s"][1]
    clip, scale = spec["output"]["clip"], spec["action_scale"]
    kp, kd, limit = spec["pd"]["kp"], spec["pd"]["kd"], spec["torque_limit"]
    last_action = np.zeros(len(names))
    hist, heights, upright = None, [], []
    x0 = d.qpos[0]
    for _ in range(int(4.0 / spec["rates"]["control_dt_s"])):
        quat = d.qpos[3:7]
        yaw = np.arctan2(2 * (quat[0] * quat[3] + quat[1] * quat[2]), 1 - 2 * (quat[2] ** 2 + quat[3] ** 2))
        err = np.angle(np.exp(1j * (heading - yaw)))
        omega = np.clip(cmd["heading_gain_per_s"] * err, *cmd["omega_z_clip_rad_s"])
        raw = {"ang_vel": d.qvel[3:6], "projected_gravity": rotate_into_base(quat, np.array([0.0, 0.0, -1.0])),
               "commands": np.array([v_x, omega]), "last_actions": last_action}
        o = np.zeros(spec["observation"]["size"], np.float32)
        for p in spec["observation"]["pieces"]:
            if p["name"] == "leg_joint_pos":
                value = np.array([d.qpos[qadr[j]] for j in p["joints"]]) - np.array(p["subtract"])
            elif p["name"] == "joint_vel":
                value = np.array([d.qvel[vadr[j]] for j in p["joints"]])
            else:
                value = raw[p["name"]]
            o[p["offset"]:p["offset"] + p["size"]] = np.array(p["scale"]) * value
        hist = np.repeat(o[None], spec["input"]["history_len"], 0) if hist is None else np.concatenate([hist[1:], o[None]])
        with torch.no_grad():
            a = np.clip(policy(torch.from_numpy(hist[None]))[0].numpy(), -clip, clip)
        for _ in range(spec["rates"]["decimation"]):
            for i, n in enumerate(names):
                wheel = n.startswith("wheel")
                q_t = spec["default_joint_pos"][n] + (0.0 if wheel else scale["leg_rad"] * a[i])
                qd_t = scale["wheel_rad_s"] * a[i] if wheel else 0.0
                tau = kp[n] * (q_t - d.qpos[qadr[n]]) + kd[n] * (qd_t - d.qvel[vadr[n]])
                d.ctrl[act[n]] = spec["nominal"]["motor_strength"] * np.clip(tau, -limit[n], limit[n])
            mujoco.mj_step(m, d)
        last_action = a
        heights.append(d.qpos[2])
        upright.append(raw["projected_gravity"][2])
    assert min(heights) > 0.3, min(heights)               # it stands: base 0.56 m nominal
    assert max(upright) < -0.8                             # and stays upright
    assert d.qpos[0] - x0 > 1.0, d.qpos[0] - x0           # and drives: 2 m at a perfect 0.5 m/s over 4 s
