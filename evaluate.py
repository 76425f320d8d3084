"""Evaluation of DynaWM checkpoints: the paper's protocol run in the simulator, policy export, and the CLI.

The metrics are metrics.py's; the protocol's constants and grid, the paper's method labels, the progress bar, the
aggregation into cells, results.json (written and read), the tables and the figures report.py's; --video and --view
video.py's; --reference-hop hop_check.py's; the stand-up test recovery.py's; --export export.py's (imports run
evaluate -> video, hop_check, recovery, export -> report -> metrics; those four take this module's scene helpers
inside their functions).
Importing this module stays cheap: torch, mujoco, env.py and matplotlib are imported only inside the functions that
need them.
"""
from __future__ import annotations

import argparse
import copy
import math
import os
import signal
import sys
import time

import numpy as np

import export
import hop_check
import recovery
import video
from config import ConfigError, check_output_dir
from metrics import MotionAccumulator, SuccessDetector, mean_std
from report import (PAPER_KEYS, PROTOCOL, RESULTS_FORMAT, EvalError, Progress, _lane, aggregate_representation,
                    check_same_robot, grid_lanes, load_paper_results, method_label, read_results,
                    representation_metrics, stairs_cell, write_compare, write_outputs)


# --quick: fewer robots and cells, each trial as long as the protocol's (a climber has the time to climb)
QUICK = {"agents": 16, "treads_m": [0.32]}

# Randomization ranges neutralized when only friction is drawn (probe, Table V scenes).
_NEUTRAL_RANGES = {"added_base_mass": 0.0, "com_x": 0.0, "com_y": 0.0, "com_z": 0.0, "kp_factor": 1.0,
                   "kd_factor": 1.0, "motor_strength": 1.0, "init_joint_factor": 1.0}


# ----------------------------------------------------------------------------------------------
# Checkpoint, policy and environment
# ----------------------------------------------------------------------------------------------
def load_agent(path: str):
    """(cfg, agent, ckpt) via checkpoint.load_checkpoint, with every failure as an EvalError."""
    import checkpoint
    from config import upgrade_config
    try:
        cfg, agent, ckpt = checkpoint.load_checkpoint(path, device="cpu")
        ckpt["config"] = cfg = upgrade_config(cfg)[0]    # keys added since it was written: config.LEGACY_VALUES
        return cfg, agent, ckpt
    except (FileNotFoundError, ValueError) as e:
        raise EvalError(str(e)) from None
    except (KeyError, TypeError, AttributeError) as e:
        raise EvalError(f"{path} is not a complete DynaWM checkpoint ({type(e).__name__}: {e})") from None


def choose_policy(agent, policy: str | None) -> str:
    """'student' (deployed: student encoder + actor, §IV-D) unless the variant has no student
    encoder (rma: teacher with privileged input) or --policy asks otherwise."""
    if policy is None:
        policy = "teacher" if agent.student_encoder is None else "student"
    if policy == "student" and agent.student_encoder is None:
        raise EvalError(f"method {agent.method!r} has no student encoder; use --policy teacher")
    if policy == "teacher" and agent.teacher_encoder is None:
        raise EvalError(f"method {agent.method!r} has no teacher encoder; use --policy student")
    return policy


def make_actor(agent, policy: str):
    """(obs dict, active mask or None) -> (N, 8) float32 deterministic actions of the chosen policy; robots not
    active (decided, frozen) get zeros and cost no network pass."""
    import torch

    @torch.no_grad()
    def act(obs: dict, active=None) -> np.ndarray:
        rows = slice(None) if active is None else np.flatnonzero(active)
        out = np.zeros((obs["obs"].shape[0], 8), np.float32)
        o = torch.from_numpy(obs["obs"][rows])
        if policy == "teacher":
            a = agent.act_teacher(torch.from_numpy(obs["privileged"][rows]), o)
        else:
            a = agent.act_student(torch.from_numpy(obs["obs_history"][rows]), o)
        out[rows] = a.numpy()
        return out

    return act


def stairs_scene() -> dict:
    """The evaluation stairs layout (lane width, run-up, start, landing, sample spacing): the env's
    current defaults, so that every checkpoint is tested on the same stairs whatever its config."""
    import config
    return copy.deepcopy(config.default_env_config()["terrain"]["stairs"])


def _with_overrides(c: dict, overrides) -> dict:
    """An env config with `--set env.KEY=VALUE` overrides applied; a bad key is an EvalError."""
    import config
    if not overrides:
        return c
    try:
        return config.apply_overrides({"env": c}, list(overrides))["env"]
    except config.ConfigError as e:
        raise EvalError(str(e)) from None


def eval_base(cfg_env: dict) -> dict:
    """A copy of the checkpoint's env config for a test: physics on all cores, whatever the training used
    (a training beside another one ran with env.sim.nthread=1), the stair aids' reward terms off, upright starts
    and a fall that ends the trial (the stand-up test, recovery.py, sets its own); --set env.sim.nthread=N still
    applies."""
    import stair_aids
    c = copy.deepcopy(cfg_env)
    c["sim"]["nthread"] = 0
    c["init"]["fallen_prob"] = 0.0              # upright starts, and a fall ends a trial (recovery.py: the stand-up)
    c["termination"]["down_time_s"] = 0.0
    scales = c["rewards"]["scales"]
    for name in scales:                       # training aids' rewards: a test reads none, and they cost time
        if hasattr(stair_aids.StairAids, f"_reward_{name}"):
            scales[name] = 0.0
    return c


def scene_env_cfg(cfg_env: dict, lanes: list, command_vx: float, episode_s: float, friction=None,
                  noise: bool = False, randomize: bool = False, overrides=(), start_x=None) -> dict:
    """The checkpoint's env config turned into an evaluation scene: stairs lanes, fixed forward
    command (and heading +x where the checkpoint trained on heading commands), no curriculum;
    noise and randomization off unless asked; `friction` = [lo, hi] draws only friction (the other
    randomized parameters held at their nominal values); `start_x` moves the spawn point along the run-up."""
    c = eval_base(cfg_env)
    c["terrain"]["mode"] = "stairs"
    c["terrain"]["curriculum"] = False
    c["terrain"]["stairs"] = stairs_scene()
    c["terrain"]["stairs"]["lanes"] = copy.deepcopy(lanes)
    if start_x is not None:
        c["terrain"]["stairs"]["start_x"] = float(start_x)
    c["commands"]["lin_vel_x"] = [float(command_vx)] * 2
    if c["commands"].get("heading_command"):
        # trained on heading commands: hold heading +x (the lanes' direction) with the training
        # heading controller, as a driver would; ω_z = 0 open loop lets yaw drift off the lane
        c["commands"]["heading"] = [0.0, 0.0]
    else:
        c["commands"]["ang_vel_z"] = [0.0, 0.0]
    c["episode_length_s"] = float(episode_s)
    c["observation"]["noise"]["enabled"] = bool(noise)
    r = c["randomization"]
    r["enabled"] = bool(randomize)
    if friction is not None:
        r["friction"] = [float(friction[0]), float(friction[1])]
        if not randomize:
            r["enabled"] = True
            for key, value in r.items():
                if key == "friction" or not isinstance(value, list):
                    continue
                if key == "restitution":
                    r[key] = [r["nominal_restitution"]] * 2
                elif key in _NEUTRAL_RANGES:
                    r[key] = [_NEUTRAL_RANGES[key]] * 2
                else:  # a new randomized parameter: refuse to guess its nominal value
                    raise EvalError(f"evaluate.py does not know the nominal value of env.randomization.{key}")
    c = _with_overrides(c, overrides)
    return c


def make_env(cfg_env: dict, num_envs: int, seed: int, ckpt: dict, privileged: bool = True):
    """Build the env and check that it is the one the checkpoint was trained for.

    The stall termination is switched off: it is a training aid of the stairs-practice stages (not in the paper),
    and a test that kept it would end a robot that stops for termination.stall_time_s as a fall, where the
    protocol calls it stalled at the time limit and gives it the whole time to climb (docs/choices.md).
    """
    import config
    import env as envmod
    cfg_env = {**cfg_env, "termination": {**cfg_env["termination"], "stall_time_s": 0.0}}
    try:
        env = envmod.WheelLeggedEnv(cfg_env, num_envs, seed=seed, privileged=privileged)
    except config.ConfigError as e:
        raise EvalError(f"incompatible config: the checkpoint's env config fails here ({e})") from None
    for name, mine in (("obs_layout", env.obs_layout), ("privileged_layout", env.privileged_layout)):
        theirs = [(str(n), int(k)) for n, k in ckpt[name]]
        mine = [(str(n), int(k)) for n, k in mine]
        if theirs != mine:
            raise EvalError(f"incompatible config: checkpoint {name} {theirs} (size {sum(k for _, k in theirs)}) "
                            f"!= env {mine} (size {sum(k for _, k in mine)})")
    if int(ckpt["num_actions"]) != env.num_actions:
        raise EvalError(f"incompatible config: checkpoint has {ckpt['num_actions']} actions, env {env.num_actions}")
    return env


def _nominal_distance(scene: dict, lane: dict, start_x: float, goal_past: float) -> float:
    treads = lane["num_steps"] * (lane["tread"] + lane["tread_noise"])
    return scene["run_up"] + treads + goal_past - start_x


def stairs_steps(lanes: list, command_vx: float, dt: float, start_x=None) -> int:
    """Policy steps of a stairs test: the time limit of its longest lane (time_factor x start-to-goal / command)."""
    scene = stairs_scene()
    start = scene["start_x"] if start_x is None else start_x
    longest = max(_nominal_distance(scene, ln, start, PROTOCOL["goal_past_top_m"]) for ln in lanes)
    return int(math.ceil(PROTOCOL["time_factor"] * longest / command_vx / dt))


def run_stairs(agent, policy: str, ckpt: dict, cfg_env: dict, lanes: list, agents_per_lane: int,
               command_vx: float, seed: int, friction=None, noise=False, randomize=False, overrides=(),
               max_time_s=None, on_step=None, progress=None, privileged=None) -> dict:
    """Run agents_per_lane robots on each lane until every robot's first episode is decided.

    Returns per robot: lane index, outcome code, decision time (s), and the motion metrics over the
    climb window [first riser - motion_window_before_m, goal line], pre-termination steps only.
    `max_time_s` caps every time limit (video). `on_step(env, running)` is called after every step with the robots
    still undecided (video, student_gap.py); `progress` (a Progress) counts the steps. `privileged` builds s_t for a
    student too (default: only for the teacher, the student needs none).
    """
    p = PROTOCOL
    v = float(command_vx)
    dt = cfg_env["sim"]["dt"] * cfg_env["sim"]["decimation"]
    episode_s = 1.1 * stairs_steps(lanes, v, dt) * dt + 1.0   # the env's own time-out never comes first
    c = scene_env_cfg(cfg_env, lanes, v, episode_s, friction, noise, randomize, overrides)
    n = len(lanes) * agents_per_lane
    env = make_env(c, n, seed, ckpt, privileged=policy == "teacher" if privileged is None else privileged)
    act = make_actor(agent, policy)
    obs = env.reset()
    x0, y0 = env.base_pos[:, 0].copy(), env.base_pos[:, 1].copy()
    goal = env.stairs_top_x + p["goal_past_top_m"]
    limit = np.ceil(p["time_factor"] * (goal - x0) / v / env.dt).astype(np.int64)
    if max_time_s is not None:
        limit = np.minimum(limit, int(math.ceil(max_time_s / env.dt)))
    half_lane = c["terrain"]["stairs"]["lane_width"] / 2
    window_lo = env.stairs_start_x - p["motion_window_before_m"]
    det = SuccessDetector(goal, limit)
    motion = MotionAccumulator(n)
    passed = np.zeros(n, np.int64)            # the most risers a robot's both wheels were past before its outcome
    while not det.finished:
        active = det.active
        obs, _, done, info = env.step(act(obs, active), active=active)   # decided robots stand frozen: no physics
        passed = np.where(active & ~done, np.maximum(passed, env.risers_passed()), passed)
        x = env.base_pos[:, 0]
        in_window = active & ~done & (x >= window_lo) & (x < goal)
        motion.update(env.joint_pos, env.torques, env.joint_vel, env.base_lin_acc, in_window)
        det.update(x, done, info["time_outs"], np.abs(env.base_pos[:, 1] - y0) > half_lane)
        if on_step is not None:
            on_step(env, det.active)
        if progress is not None:
            progress.step(active.sum())
    return {"lane": env.terrain_type.copy(), "outcome": det.outcome.copy(), "risers_passed": passed,
            "time_s": det.decided_step * env.dt, "motion": motion.result()}


def run_flat(agent, policy: str, ckpt: dict, cfg_env: dict, num_agents: int, seed: int, noise=False,
             randomize=False, overrides=(), progress=None) -> dict:
    """Flat-ground command tracking: each robot's first episode under the training command ranges.

    Returns per robot the mean over its steps of the two tracking terms' values (Table III's exp
    kernels: 1 is perfect tracking, so these are fractions of their maximum) and 100 where its episode
    ended in a termination rather than the time limit, else 0 (flat_means averages them).
    """
    c = eval_base(cfg_env)
    c["terrain"]["mode"] = "flat"
    c["terrain"]["curriculum"] = False
    c["terrain"]["stairs"] = stairs_scene()   # unused on flat ground; current keys, so --set env.terrain.stairs.* applies
    c["episode_length_s"] = float(PROTOCOL["flat"]["episode_s"])
    c["observation"]["noise"]["enabled"] = bool(noise)
    c["randomization"]["enabled"] = bool(randomize)
    c = _with_overrides(c, overrides)
    env = make_env(c, num_agents, seed, ckpt, privileged=policy == "teacher")
    act = make_actor(agent, policy)
    obs = env.reset()
    active, fell = np.ones(num_agents, bool), np.zeros(num_agents, bool)
    lin, ang, steps = np.zeros(num_agents), np.zeros(num_agents), np.zeros(num_agents)
    while active.any():
        obs, _, done, info = env.step(act(obs, active), active=active)   # robots whose episode ended stand frozen
        live = active & ~done          # the state after a done belongs to the next episode
        lin += np.where(live, env._reward_tracking_lin_vel(), 0.0)
        ang += np.where(live, env._reward_tracking_ang_vel(), 0.0)
        steps += live
        if progress is not None:
            progress.step(active.sum())
        fell |= active & done & ~info["time_outs"]
        active &= ~done
    steps = np.maximum(steps, 1)
    return {"tracking_lin_vel": lin / steps, "tracking_ang_vel": ang / steps, "fell": 100.0 * fell}


def split_runs(out: dict, run_of: np.ndarray, runs: int) -> list:
    """Per-run copies of a runner's per-robot (or per-sample) arrays, `run_of` the run of each entry: one batch of
    runs x robots simulates the protocol's runs at once, on all cores, instead of one small batch after another."""
    def take(x, m):
        if isinstance(x, dict):
            return {k: take(v, m) for k, v in x.items()}
        return x[m] if isinstance(x, np.ndarray) and x.shape[:1] == m.shape else x
    return [take(out, run_of == r) for r in range(runs)]


def flat_means(out: dict, robots=slice(None)) -> dict:
    """run_flat's per-robot results as the flat-ground row: the mean over `robots` (all by default)."""
    return {k: float(np.mean(v[robots])) for k, v in out.items()}


def probe_plan(dt: float) -> tuple:
    """(lanes, start_x, policy steps) of the representation probe."""
    pp = PROTOCOL["probe"]
    lanes = [_lane(pp["tread_m"], r, pp["num_steps"]) for r in pp["risers_m"]]
    start_x = stairs_scene()["run_up"] - pp["start_before_first_riser_m"]
    return lanes, start_x, stairs_steps(lanes[:1], PROTOCOL["command_vx_m_s"], dt, start_x)


def run_probe(agent, policy: str, ckpt: dict, cfg_env: dict, num_agents: int, seed: int, noise=False,
              randomize=False, overrides=(), progress=None, runs: int = 1) -> dict:
    """Latents of both encoders on the same steps, on lanes with risers 0-0.20 m and friction
    from the checkpoint's training range. Samples: every k-th step, robots on the flight
    (from window_before_first_riser_m before the first riser to the top landing), not done."""
    import torch
    pp, v = PROTOCOL["probe"], PROTOCOL["command_vx_m_s"]
    dt = cfg_env["sim"]["dt"] * cfg_env["sim"]["decimation"]
    lanes, start_x, steps = probe_plan(dt)
    per_lane = max(1, int(round(num_agents / len(lanes)))) * runs     # `runs` blocks of num_agents robots
    c = scene_env_cfg(cfg_env, lanes, v, steps * dt + 1.0, cfg_env["randomization"]["friction"], noise, randomize,
                      overrides, start_x=start_x)
    n = len(lanes) * per_lane
    env = make_env(c, n, seed, ckpt)
    act = make_actor(agent, policy)
    obs = env.reset()
    out = {k: [] for k in ("teacher", "student", "height", "friction", "agent", "step")}
    for t in range(steps):
        obs, _, done, _ = env.step(act(obs))
        if progress is not None:
            progress.step(env.num_envs)
        if t % pp["sample_every_steps"]:
            continue
        x = env.base_pos[:, 0]
        sel = np.flatnonzero(~done & (x >= env.stairs_start_x - pp["window_before_first_riser_m"])
                             & (x < env.stairs_top_x))
        if sel.size == 0:
            continue
        with torch.no_grad():
            if agent.teacher_encoder is not None:
                out["teacher"].append(agent.teacher_latent(torch.from_numpy(obs["privileged"][sel])).numpy())
            if agent.student_encoder is not None:
                out["student"].append(agent.student_latent(torch.from_numpy(obs["obs_history"][sel])).numpy())
        out["height"].append(env.terrain_label[sel])
        out["friction"].append(env.friction[sel])
        out["agent"].append(sel)
        out["step"].append(np.full(sel.size, t))
    d = agent.latent_dim
    res = {k: (np.concatenate(v) if v else np.zeros((0, d) if k in ("teacher", "student") else 0))
           for k, v in out.items()}
    for k in ("teacher", "student"):
        if (agent.teacher_encoder if k == "teacher" else agent.student_encoder) is None:
            res[k] = None
    res["num_robots"] = n
    res["run"] = (res["agent"] // len(lanes)) % runs                    # a robot's block, as in split_runs
    return res


def evaluate_checkpoint(path: str, runs: int = 5, agents: int = 150, policy: str | None = None, seed: int = 0,
                        noise: bool = False, randomize: bool = False, overrides=(), log=print,
                        risers=None, probe_only: bool = False, flat_only: bool = False, treads=None,
                        quick: bool = False, progress: bool = True, recovery_only: bool = False):
    """Run the whole protocol on one checkpoint. Returns (results dict, probe samples per run).

    `risers` and `treads` (m) replace Table II's, e.g. lower risers for a policy still on the curriculum.
    `quick` marks a reduced run (--quick: fewer robots and cells, every trial as long as the protocol's) in
    the results, so that its tables and figures say so. `progress`: a tqdm bar over the whole evaluation.
    `probe_only` runs only the representation probe (Table I, PCA): the results then hold no
    "success", "table5" or "flat" entries. `flat_only` runs only the flat-ground tracking test: the
    results hold "flat" and no "success", "table5" or "representation", and no probe samples come back.
    `recovery_only` runs only the stand-up test (recovery.py): the results hold "recovery" alone.
    Each section draws its own seeds, so a section run alone gives the numbers of the full protocol.
    """
    import checkpoint
    if probe_only + flat_only + recovery_only > 1:
        raise ValueError("probe_only, flat_only and recovery_only exclude each other")
    only = probe_only or flat_only or recovery_only
    risers = [float(h) for h in (PROTOCOL["risers_m"] if risers is None else risers)]
    treads = [float(t) for t in (PROTOCOL["treads_m"] if treads is None else treads)]
    cfg, agent, ckpt = load_agent(path)
    policy = choose_policy(agent, policy)
    paper = load_paper_results()
    variant = ckpt["variant"]
    cfg_env = cfg["env"]
    lanes = grid_lanes(risers, treads)
    dt = cfg_env["sim"]["dt"] * cfg_env["sim"]["decimation"]
    # the sections and their planned policy steps (the bar's units); each simulates all runs at once
    sections = []
    if flat_only or not only:
        sections.append(("flat ground", int(math.ceil(PROTOCOL["flat"]["episode_s"] / dt))))
    if not only:
        sections.append(("Table II grid", stairs_steps(lanes, PROTOCOL["command_vx_m_s"], dt)))
        sections += [(f"Table V {name}", stairs_steps([sc["lane"]], sc["command_vx_m_s"], dt))
                     for name, sc in PROTOCOL["table5"].items()]
    if recovery_only or not only:
        sections += [(f"stand up {st}", recovery.recovery_steps(dt)) for st in PROTOCOL["recovery"]["states"]]
    if probe_only or not only:
        sections.append(("probe", probe_plan(dt)[2]))
    plan = dict(sections)
    kw = dict(noise=noise, randomize=randomize, overrides=overrides)
    # before any work: one robot on one lane fails here for a checkpoint this env cannot take, or a bad --set
    make_env(scene_env_cfg(cfg_env, lanes[:1], PROTOCOL["command_vx_m_s"], 1.0, **kw), 1, seed, ckpt)
    bar = Progress(sum(plan.values()), enabled=progress)
    grid_runs, t5_runs, probe_runs, flat_runs, rec_runs = [], {}, [], [], {}
    t_start = time.time()
    # Every section simulates its `runs` x `agents` robots in one batch (robot i belongs to run (i // lanes) % runs);
    # a Table V scene has a lane per run, so that each run meets its own draw of an irregular flight.
    try:
        if flat_only or not only:
            out = run_flat(agent, policy, ckpt, cfg_env, agents * runs, seed + 3, **kw,
                           progress=bar.section("flat ground", plan["flat ground"], "flat"))
            run_of = np.arange(agents * runs) % runs
            flat_runs = [flat_means(out, run_of == r) for r in range(runs)]
        if not only:
            out = run_stairs(agent, policy, ckpt, cfg_env, lanes, agents * runs, PROTOCOL["command_vx_m_s"], seed,
                             **kw, progress=bar.section("Table II grid", plan["Table II grid"], "grid"))
            grid_runs = split_runs(out, (np.arange(out["lane"].size) // len(lanes)) % runs, runs)
            for name, sc in PROTOCOL["table5"].items():
                out = run_stairs(agent, policy, ckpt, cfg_env, [sc["lane"]] * runs, agents, sc["command_vx_m_s"],
                                 seed + 1, friction=sc["friction"], **kw,
                                 progress=bar.section(f"Table V {name}", plan[f"Table V {name}"], name))
                t5_runs[name] = split_runs(out, out["lane"], runs)
        if recovery_only or not only:
            for k, st in enumerate(PROTOCOL["recovery"]["states"]):
                out = recovery.run_recovery(agent, policy, ckpt, cfg_env, st, agents * runs, seed + 4 + k, **kw,
                                            progress=bar.section(f"stand up {st}", plan[f"stand up {st}"], st))
                rec_runs[st] = split_runs(out, np.arange(agents * runs) % runs, runs)
        if probe_only or not only:
            out = run_probe(agent, policy, ckpt, cfg_env, agents, seed + 2, **kw, runs=runs,
                            progress=bar.section("probe", plan["probe"], "probe"))
            probe_runs = [{**p, "num_robots": out["num_robots"] // runs} for p in split_runs(out, out["run"], runs)]
    finally:
        bar.close()
    log(f"evaluated {runs} run{'s' if runs != 1 else ''} in {time.time() - t_start:.0f} s")

    results = {
        "format_version": RESULTS_FORMAT,
        "checkpoint": os.path.abspath(path),
        "variant": variant,
        "method": agent.method,
        "method_label": method_label(variant, paper),
        "paper_key": PAPER_KEYS.get(variant),
        "iteration": int(ckpt.get("iteration", -1)),
        "policy": policy,
        "robot": checkpoint.robot_signature(ckpt),
        "protocol": {**copy.deepcopy(PROTOCOL), "risers_m": risers, "treads_m": treads, "runs": runs,
                     "agents_per_lane": agents, "seed": seed,
                     "noise": noise, "randomization": randomize, "overrides": list(overrides),
                     "quick": quick, "probe_only": probe_only, "flat_only": flat_only, "recovery_only": recovery_only,
                     "policy_dt_s": cfg_env["sim"]["dt"] * cfg_env["sim"]["decimation"],
                     "training_friction_range": cfg_env["randomization"]["friction"],
                     "stairs_scene": {k: v for k, v in stairs_scene().items() if k != "lanes"}},
    }
    if probe_runs:
        rep_runs = [representation_metrics(p) for p in probe_runs]
        results["protocol"]["probe_robots_per_run"] = int(probe_runs[0]["num_robots"])
        results["representation"] = {**aggregate_representation(rep_runs), "per_run": rep_runs}
    if flat_runs:
        results["flat"] = {k: mean_std([run[k] for run in flat_runs]) for k in flat_runs[0]}
    if rec_runs:
        results["recovery"] = recovery.recovery_cells(rec_runs)
    if grid_runs:
        grid = []
        for i, ln in enumerate(lanes):
            cell = stairs_cell(grid_runs, lambda run, i=i: run["lane"] == i)
            grid.append({"tread": ln["tread"], "riser": ln["riser"], **cell})
        by_riser = {f"{rz:.2f}": stairs_cell(grid_runs, lambda run, rz=rz: np.isin(
            run["lane"], [i for i, ln in enumerate(lanes) if ln["riser"] == rz])) for rz in risers}
        table5 = {}
        for name, sc in PROTOCOL["table5"].items():
            table5[name] = {**stairs_cell(t5_runs[name], lambda run: np.ones(run["outcome"].size, bool)),
                            "lane": sc["lane"], "command_vx_m_s": sc["command_vx_m_s"], "friction": sc["friction"]}
        results.update({"success": {"grid": grid, "by_riser": by_riser}, "table5": table5})
    results["wall_time_s"] = round(time.time() - t_start, 1)
    # the work: robot physics steps simulated per section (frozen robots cost none), against the wall time
    results["timing"] = {k: {"wall_s": round(bar.wall_s[k], 1), "robot_physics_steps": n * cfg_env["sim"]["decimation"],
                             "us_per_robot_physics_step": round(1e6 * bar.wall_s[k] / max(1, n * cfg_env["sim"]["decimation"]), 2)}
                         for k, n in bar.robot_steps.items()}
    return results, probe_runs


# ----------------------------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------------------------
def bench_physics(path: str, steps: int = 100, log=print) -> dict:
    """--bench: µs of wall time per robot physics step on the Table II grid's box lanes at 150 robots a lane, raw
    Batch.step against the whole env.step with the policy: the physics limit of an evaluation is its robot
    physics steps (results.json "timing") times the raw figure."""
    cfg, agent, ckpt = load_agent(path)
    c = scene_env_cfg(cfg["env"], grid_lanes(PROTOCOL["risers_m"], PROTOCOL["treads_m"]), PROTOCOL["command_vx_m_s"], 30.0)
    env = make_env(c, 150 * len(PROTOCOL["risers_m"]) * len(PROTOCOL["treads_m"]), 0, ckpt)
    act = make_actor(agent, choose_policy(agent, None))
    obs = env.reset()
    for _ in range(20):                      # off the spawn drop
        obs, *_ = env.step(act(obs))
    n = steps * env.decimation * env.num_envs
    t = time.perf_counter()
    for _ in range(steps * env.decimation):
        env.batch.step()
    raw = 1e6 * (time.perf_counter() - t) / n
    obs = env.get_observations()
    t = time.perf_counter()
    for _ in range(steps):
        obs, *_ = env.step(act(obs))
    full = 1e6 * (time.perf_counter() - t) / n
    out = {"robots": env.num_envs, "raw_us_per_robot_physics_step": round(raw, 2),
           "env_and_policy_us_per_robot_physics_step": round(full, 2)}
    log(f"{env.num_envs} robots on the grid's box lanes: {raw:.1f} µs per robot physics step raw (Batch.step), "
        f"{full:.1f} µs with env.step and the policy")
    return out


# names train.py gives every run's checkpoints: the default output folder names the run too
GENERIC_CHECKPOINTS = ("last", "final")


def _default_out(ckpt_path: str) -> str:
    """runs/eval-<checkpoint name>/ (outside the tracked folders); a run folder's generic checkpoint
    (last.pt, final.pt, ckpt_N.pt, stage_X.pt) is named with its run: runs/eval-<run>-<name>/."""
    folder, name = os.path.split(os.path.abspath(ckpt_path))
    stem = os.path.splitext(name)[0]
    if stem in GENERIC_CHECKPOINTS or stem.startswith(("ckpt_", "stage_")):
        run = os.path.dirname(folder) if os.path.basename(folder) == "checkpoints" else folder
        stem = f"{os.path.basename(run)}-{stem}"
    return os.path.join("runs", f"eval-{stem}")


def _robot_of(path: str) -> dict:
    """{'checkpoint', 'robot'} of a checkpoint or results.json, for the --compare check."""
    if path.endswith(".json"):
        res = read_results(path)
        return {"checkpoint": res["checkpoint"], "robot": res["robot"]}
    import checkpoint
    try:
        ckpt = checkpoint.read_checkpoint(path)
        return {"checkpoint": os.path.abspath(path), "robot": checkpoint.robot_signature(ckpt)}
    except (FileNotFoundError, ValueError) as e:
        raise EvalError(str(e)) from None
    except (KeyError, TypeError) as e:
        raise EvalError(f"{path} is not a complete DynaWM checkpoint ({type(e).__name__}: {e})") from None


def _results_for(path: str, out_dir: str, a, log) -> dict:
    """Evaluate a checkpoint into out_dir, or read a results.json written earlier."""
    if path.endswith(".json"):
        return read_results(path)
    res, probes = evaluate_checkpoint(path, a.runs, a.agents, a.policy, a.seed, a.noise, a.randomize, a.set,
                                      log, risers=a.risers, probe_only=a.probe_only, flat_only=a.flat_only,
                                      treads=a.treads, quick=a.quick, progress=not a.no_progress,
                                      recovery_only=a.recovery_only)
    files = write_outputs(out_dir, res, probes, a.save_latents)
    log(f"wrote {out_dir}/: " + ", ".join(files))
    return res


def _riser_list(text: str) -> list:
    """argparse type of --risers: comma-separated positive heights in metres."""
    try:
        risers = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--risers takes comma-separated metres, e.g. 0.04,0.08, got '{text}'")
    if not risers or min(risers) <= 0 or max(risers) > 0.4:
        raise argparse.ArgumentTypeError(f"--risers: heights must lie in (0, 0.4] m, got '{text}'")
    return risers


def main(argv=None) -> int:
    """CLI entry point; returns the exit status."""
    p = argparse.ArgumentParser(
        description="Evaluate a DynaWM checkpoint with the paper's protocol (Tables I, II, V, PCA and motion "
                    "figures), export the deployed policy, or watch it. --export, --video and --view each do "
                    "only that; without them the evaluation runs.")
    p.add_argument("checkpoint", nargs="?", help="checkpoint written by train.py")
    p.add_argument("--out", help="output folder (default: runs/eval-<checkpoint name>)")
    p.add_argument("--runs", type=int, help="independent evaluation runs (paper: 5)")
    p.add_argument("--agents", type=int, help="robots per stair configuration and per probe (paper: 150)")
    p.add_argument("--quick", action="store_true",
                   help="a reduced run in about a minute: 1 run x 16 robots, the 32 cm treads only, every trial as "
                        "long as the protocol's (its tables and figures say 'quick')")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--bench", action="store_true",
                   help="only time the physics on the grid's box lanes (µs per robot physics step, raw and whole)")
    p.add_argument("--policy", choices=("student", "teacher"),
                   help="default: student (deployed, §IV-D); rma has only the teacher")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--risers", type=_riser_list, metavar="M,M,...",
                   help="Table II risers in metres instead of the paper's 0.12,0.16,0.18,0.20 (e.g. lower ones)")
    p.add_argument("--probe-only", action="store_true",
                   help="only the representation probe (Table I, PCA figure); minutes at the paper's 5 x 150")
    p.add_argument("--flat-only", action="store_true",
                   help="only the flat-ground tracking test (v_x and omega_z tracking of max, falls); the same "
                        "numbers as the full evaluation's flat-ground section")
    p.add_argument("--recovery-only", action="store_true",
                   help="only the stand-up test: robots start lying in each of §IV-A's four states (front, back, "
                        "either side) and must be upright for 1 s within 5 s")
    p.add_argument("--noise", action=argparse.BooleanOptionalAction, default=True,
                   help="the training's observation noise (default on: without noise or --randomize every robot of a "
                        "lane is the same trajectory, and 150 robots are one sample); --no-noise turns it off")
    p.add_argument("--randomize", action="store_true", help="domain randomization on (default off)")
    p.add_argument("--set", action="append", default=[], metavar="env.KEY=VALUE",
                   help="override the evaluation env config, e.g. --set env.sim.nthread=2")
    p.add_argument("--save-latents", action="store_true", help="also write DIR/latents.npz")
    p.add_argument("--export", metavar="DIR", help="write DIR/policy.pt (TorchScript) and DIR/policy.json")
    p.add_argument("--video", metavar="FILE.mp4", help="render evaluation episodes offscreen")
    p.add_argument("--view", action="store_true", help="open the interactive MuJoCo viewer")
    p.add_argument("--compare", nargs="+", metavar="CKPT",
                   help="evaluate several checkpoints (or read their results.json) into one table")
    p.add_argument("--reference-hop", action="store_true",
                   help="only play the config's reference hop (env.rewards.hop_ref_*) over the teacher on box "
                        "stairs (--risers, default 0.12; 32 cm treads, 6 steps) and report the treads reached")
    p.add_argument("--hop-mix", type=hop_check.mix_list, metavar="B[,B...]",
                   help="with --reference-hop: the action mix weights β_mix in [0, 1] to play, one group of robots "
                        "each (1 = the reference alone in its zones, the default; 0 = the teacher alone)")
    a = p.parse_args(argv)
    if a.runs is not None and a.runs < 1 or a.agents is not None and a.agents < 1:
        p.error("--runs and --agents must be >= 1")
    for flag, given in (("--probe-only", a.probe_only), ("--flat-only", a.flat_only),
                        ("--recovery-only", a.recovery_only)):
        if given and a.risers:
            p.error(f"--risers sets Table II's stairs grid, which {flag} does not run")
    if a.probe_only + a.flat_only + a.recovery_only > 1:
        p.error("--probe-only, --flat-only and --recovery-only exclude each other")
    for flag, given in (("--flat-only", a.flat_only), ("--recovery-only", a.recovery_only)):
        if given and a.save_latents:
            p.error(f"--save-latents stores the probe's latents, which {flag} does not run")
    a.runs = a.runs or (1 if a.quick else 5)
    a.treads = QUICK["treads_m"] if a.quick else None
    if a.hop_mix is not None and not a.reference_hop:
        p.error("--hop-mix goes with --reference-hop")
    a.hop_mix = a.hop_mix or [1.0]
    if a.reference_hop and (a.policy == "student" or a.probe_only or a.flat_only or a.compare):
        p.error("--reference-hop plays over the teacher alone; it takes no --policy student, --probe-only, "
                "--flat-only or --compare")
    a.agents_given = a.agents
    a.agents = a.agents or (QUICK["agents"] if a.quick else 150)
    if a.video:
        os.environ.setdefault("MUJOCO_GL", "egl")  # must precede the first mujoco import
    log = lambda msg: print(msg, file=sys.stderr, flush=True)  # noqa: E731
    interrupted = {"signal": signal.SIGINT}

    def on_term(signum, frame):                    # SIGTERM ends it as Ctrl-C does (exit 128 + signal, as train.py)
        interrupted["signal"] = signum
        raise KeyboardInterrupt

    old_term = signal.signal(signal.SIGTERM, on_term)
    import torch
    # batch-1..2000 MLPs gain nothing from intra-op threads, and their spin-waits fight the physics
    # threads for the cores (measured: 2.7 ms per tiny matmul on a busy 2-core machine)
    torch.set_num_threads(1)
    try:
        for flag, path in (("--out", a.out), ("--export", a.export)):
            if path:
                check_output_dir(path, flag)
        if a.video:
            check_output_dir(os.path.dirname(a.video) or ".", "--video", a.video)
        if a.compare:
            out = a.out or "compare"
            check_same_robot([_robot_of(path) for path in a.compare])  # before hours of evaluation
            results = []
            for i, path in enumerate(a.compare):
                sub = os.path.join(out, f"{i}-{os.path.splitext(os.path.basename(path))[0]}")
                results.append(_results_for(path, sub, a, log))
            files = write_compare(out, results)
            log(f"wrote {out}/: " + ", ".join(files))
            return 0
        if not a.checkpoint:
            p.error("a checkpoint is required (or --compare CKPT ...)")
        actions = False
        if a.bench:
            bench_physics(a.checkpoint, log=log)
            actions = True
        if a.reference_hop:
            hop_check.reference_hop_report(a, log)
            actions = True
        if a.export:
            export.export_checkpoint(a.checkpoint, a.export, log)
            actions = True
        if a.video:
            video.render_video(a.video, a.checkpoint, a.policy, a.seed, overrides=a.set, log=log)
            actions = True
        if a.view:
            video.view(a.checkpoint, a.policy, a.seed, a.set)
            actions = True
        if not actions:
            out = a.out or _default_out(a.checkpoint)
            check_output_dir(out, "--out")
            _results_for(a.checkpoint, out, a, log)
        return 0
    except (EvalError, ConfigError) as e:
        print(f"evaluate.py: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        # results are written at the end only: an interrupted evaluation leaves no partial output behind
        print("evaluate.py: interrupted; nothing written", file=sys.stderr)
        return 128 + interrupted["signal"]
    finally:
        signal.signal(signal.SIGTERM, old_term)


if __name__ == "__main__":
    sys.exit(main())
