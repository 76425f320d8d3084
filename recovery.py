"""The stand-up test (§IV-A's fallen starts): robots start lying in one of the four states and must get upright.

    python evaluate.py CKPT --recovery-only        # this section alone; the full evaluation runs it too

Success: upright (|g_xy| < 0.3 and the base at least 0.8 x its nominal height above the ground, env.is_upright) held
for `hold_s` within `limit_s` of the start, on flat ground, told to stand still (v_x = omega_z = 0). No fall ends
a trial here (a robot starts down); an unstable simulation fails it. The other sections of evaluate.py keep counting
a fall as a failure. Protocol constants: report.PROTOCOL["recovery"]; the detector: metrics.RecoveryDetector.
The scene helpers are evaluate.py's, imported inside the functions (evaluate imports this module).
"""
from __future__ import annotations

import numpy as np

from metrics import RecoveryDetector
from report import PROTOCOL


def recovery_env_cfg(cfg_env: dict, state: str, noise: bool = False, randomize: bool = False, overrides=()) -> dict:
    """The checkpoint's env config as a stand-up scene: flat ground, every reset lying in `state`, commands 0, no
    termination but the time-out and an unstable simulation within the test's time."""
    import evaluate
    p = PROTOCOL["recovery"]
    c = evaluate.eval_base(cfg_env)
    c["terrain"]["mode"] = "flat"
    c["terrain"]["curriculum"] = False
    c["terrain"]["stairs"] = evaluate.stairs_scene()    # unused on flat ground; current keys for --set
    c["commands"]["lin_vel_x"] = [0.0, 0.0]
    c["commands"]["heading_command"] = False
    c["commands"]["ang_vel_z"] = [0.0, 0.0]
    c["episode_length_s"] = float(p["limit_s"]) + 1.0
    c["init"]["fallen_prob"] = 1.0
    c["init"]["fallen_states"] = [state]
    c["termination"]["down_time_s"] = float(p["limit_s"]) + 1.0
    c["observation"]["noise"]["enabled"] = bool(noise)
    c["randomization"]["enabled"] = bool(randomize)
    return evaluate._with_overrides(c, overrides)


def recovery_steps(dt: float) -> int:
    """Policy steps of one stand-up trial."""
    return int(np.ceil(PROTOCOL["recovery"]["limit_s"] / dt - 1e-9))


def run_recovery(agent, policy: str, ckpt: dict, cfg_env: dict, state: str, num_agents: int, seed: int,
                 noise=False, randomize=False, overrides=(), progress=None) -> dict:
    """num_agents robots lying in `state`: per robot, success (bool) and the time (s) its held upright pose began
    (NaN where it failed). A robot stands frozen once decided."""
    import evaluate
    p = PROTOCOL["recovery"]
    c = recovery_env_cfg(cfg_env, state, noise, randomize, overrides)
    env = evaluate.make_env(c, num_agents, seed, ckpt, privileged=policy == "teacher")
    act = evaluate.make_actor(agent, policy)
    obs = env.reset()
    det = RecoveryDetector(num_agents, hold_steps=int(round(p["hold_s"] / env.dt)), limit_steps=recovery_steps(env.dt))
    while not det.finished:
        active = det.active
        obs, _, done, _ = env.step(act(obs, active), active=active)
        det.update(env.is_upright(), done)
        if progress is not None:
            progress.step(active.sum())
    return {"success": det.success.copy(), "upright_from_s": np.where(det.success, det.upright_from * env.dt, np.nan)}


def recovery_cells(runs_by_state: dict) -> dict:
    """results.json's `recovery`: per state the success (%) and the time to upright (s, successes only), mean ± std
    over runs; `runs_by_state` maps a state to its per-run outputs of run_recovery."""
    from metrics import mean_std
    out = {}
    for state, runs in runs_by_state.items():
        times = [float(np.nanmean(r["upright_from_s"])) if r["success"].any() else float("nan") for r in runs]
        out[state] = {"success": mean_std([100.0 * r["success"].mean() for r in runs]),
                      "time_to_upright_s": mean_std(times),
                      "robots_per_run": int(runs[0]["success"].size)}
    return out
