"""Evaluation of DynaWM checkpoints: the paper's protocol, tables, figures and a deployable export.

The first part of this file is a small numpy-only metric library (PCA, PC-Corr, linear probe,
CCA, effective rank, motion-quality metrics, success detection). train.py imports
`pc_correlation` and `effective_rank` during training, so importing this module stays cheap:
torch, mujoco, env.py and matplotlib are imported only inside the functions that need them.
"""
from __future__ import annotations

import argparse
import copy
import itertools
import json
import math
import os
import sys
import time

import numpy as np

# ----------------------------------------------------------------------------------------------
# Representation metrics (paper §II-B, §IV-B "Evaluation Metrics", Table I)
# ----------------------------------------------------------------------------------------------


def _as_2d(x) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2:
        raise ValueError(f"expected a 2-D array (samples, dims), got shape {x.shape}")
    return x


def pca(latents, num_components: int | None = None):
    """Principal component analysis of (N, d) latents.

    Returns (scores (N, k), components (k, d) as rows w_1..w_k, explained_variance (k,)).
    The components are the eigenvectors of the covariance of the centered data (paper §II-B),
    obtained from its SVD; each component's sign is fixed so that its largest-magnitude
    loading is positive, which makes the output deterministic.
    """
    x = _as_2d(latents)
    xc = x - x.mean(axis=0)
    _, s, vt = np.linalg.svd(xc, full_matrices=False)
    k = vt.shape[0] if num_components is None else min(num_components, vt.shape[0])
    vt = vt[:k]
    signs = np.sign(vt[np.arange(k), np.argmax(np.abs(vt), axis=1)])
    signs[signs == 0] = 1.0
    vt = vt * signs[:, None]
    explained = s[:k] ** 2 / max(x.shape[0] - 1, 1)
    return xc @ vt.T, vt, explained


def pearson(a, b) -> float:
    """Pearson correlation of two 1-D arrays; nan when either is constant (r is undefined)."""
    a = np.asarray(a, dtype=np.float64).ravel()
    b = np.asarray(b, dtype=np.float64).ravel()
    if a.shape != b.shape:
        raise ValueError(f"pearson: shapes differ {a.shape} vs {b.shape}")
    a = a - a.mean()
    b = b - b.mean()
    den = np.sqrt((a * a).sum() * (b * b).sum())
    if den <= 1e-300:
        return float("nan")
    return float((a * b).sum() / den)


def pc_correlation(latents, labels) -> float:
    """PC-Corr: |Pearson r| between the first principal-component score and the label.

    A fully collapsed encoder (zero latent variance) carries no information and scores 0;
    constant labels make r undefined and give nan.
    """
    x = _as_2d(latents)
    y = np.asarray(labels, dtype=np.float64).ravel()
    if y.shape[0] != x.shape[0]:
        raise ValueError(f"pc_correlation: {x.shape[0]} latents but {y.shape[0]} labels")
    if np.ptp(y) == 0:
        return float("nan")
    if np.ptp(x, axis=0).max() == 0:
        return 0.0
    scores, _, _ = pca(x, 1)
    r = pearson(scores[:, 0], y)
    return 0.0 if np.isnan(r) else abs(r)


def _split_indices(n: int, train_frac: float, seed: int, groups=None):
    """Train/test index split; with `groups`, whole groups go to one side so that correlated
    samples (the same robot at consecutive steps) never straddle the split."""
    rng = np.random.default_rng(seed)
    if groups is None:
        perm = rng.permutation(n)
        n_train = int(round(train_frac * n))
        return perm[:n_train], perm[n_train:]
    groups = np.asarray(groups).ravel()
    uniq = rng.permutation(np.unique(groups))
    if len(uniq) < 2:
        raise ValueError("linear probe: need at least 2 groups to hold one out")
    n_train = min(max(int(round(train_frac * len(uniq))), 1), len(uniq) - 1)
    train_mask = np.isin(groups, uniq[:n_train])
    return np.flatnonzero(train_mask), np.flatnonzero(~train_mask)


def ridge_fit(x, y, alpha: float = 1e-3):
    """Ridge regression with an unpenalized intercept, on standardized features.

    Minimizes ||y - b - X_std w||^2 / n + alpha ||w||^2. Returns a predict(x) function.
    """
    x = _as_2d(x)
    y = np.asarray(y, dtype=np.float64).ravel()
    mu, sd = x.mean(axis=0), x.std(axis=0)
    sd[sd == 0] = 1.0  # constant features carry nothing; avoid dividing by zero
    xs = (x - mu) / sd
    ym = y.mean()
    n, d = xs.shape
    w = np.linalg.solve(xs.T @ xs / n + alpha * np.eye(d), xs.T @ (y - ym) / n)
    return lambda xn: ((_as_2d(xn) - mu) / sd) @ w + ym


def r2_score(y_true, y_pred) -> float:
    """Coefficient of determination 1 - SSE/SST (SST about the mean of y_true)."""
    y_true = np.asarray(y_true, dtype=np.float64).ravel()
    y_pred = np.asarray(y_pred, dtype=np.float64).ravel()
    sst = ((y_true - y_true.mean()) ** 2).sum()
    if sst == 0:
        return float("nan")
    return float(1.0 - ((y_true - y_pred) ** 2).sum() / sst)


def linear_probe_r2(latents, labels, groups=None, train_frac: float = 0.7, alpha: float = 1e-3,
                    seed: int = 0) -> float:
    """Linear-probe R^2: ridge regression on the frozen latents, fitted on a train split and
    scored on the held-out split (split by `groups` when given, e.g. one group per robot)."""
    x = _as_2d(latents)
    y = np.asarray(labels, dtype=np.float64).ravel()
    if y.shape[0] != x.shape[0]:
        raise ValueError(f"linear_probe_r2: {x.shape[0]} latents but {y.shape[0]} labels")
    tr, te = _split_indices(x.shape[0], train_frac, seed, groups)
    if len(tr) == 0 or len(te) == 0:
        raise ValueError("linear_probe_r2: too few samples to split")
    predict = ridge_fit(x[tr], y[tr], alpha)
    return r2_score(y[te], predict(x[te]))


def _whiten_basis(x: np.ndarray, rtol: float) -> np.ndarray:
    """Orthonormal basis (N, r) of the centered data's column space, dropping directions whose
    singular value is below rtol * the largest (numerically collapsed dimensions)."""
    xc = x - x.mean(axis=0)
    u, s, _ = np.linalg.svd(xc, full_matrices=False)
    if s.size == 0 or s[0] == 0:
        return u[:, :0]
    return u[:, s > rtol * s[0]]


def cca(x, y, rtol: float = 1e-3) -> np.ndarray:
    """Canonical correlations between two views (N, dx) and (N, dy), in descending order.

    Computed as the singular values of U_x^T U_y, with U_* orthonormal bases of the centered
    views. Always returns min(dx, dy) values: directions that a view has collapsed (singular
    value below rtol of its largest) cannot correlate and count as 0, so the mean over
    components exposes dimensional collapse.
    """
    x, y = _as_2d(x), _as_2d(y)
    if x.shape[0] != y.shape[0]:
        raise ValueError(f"cca: {x.shape[0]} vs {y.shape[0]} samples")
    k = min(x.shape[1], y.shape[1])
    ux, uy = _whiten_basis(x, rtol), _whiten_basis(y, rtol)
    out = np.zeros(k)
    if ux.shape[1] and uy.shape[1]:
        rho = np.linalg.svd(ux.T @ uy, compute_uv=False)
        m = min(k, rho.size)
        out[:m] = np.clip(rho[:m], 0.0, 1.0)
    return out


def singular_values(latents) -> np.ndarray:
    """Singular-value spectrum of the centered latents, divided by sqrt(N) (the standard
    deviation along each principal axis), descending."""
    x = _as_2d(latents)
    xc = x - x.mean(axis=0)
    return np.linalg.svd(xc, compute_uv=False) / np.sqrt(max(x.shape[0], 1))


def effective_rank(latents) -> float:
    """Effective rank (Roy & Vetterli 2007): exp of the Shannon entropy of the normalized
    singular values p_i = s_i / sum(s) of the centered latents. 0 for constant latents."""
    s = singular_values(latents)
    total = s.sum()
    if total <= 0:
        return 0.0
    p = s / total
    p = p[p > 0]
    return float(np.exp(-(p * np.log(p)).sum()))


# ----------------------------------------------------------------------------------------------
# Motion-quality metrics (paper Fig. "motion quality", Table V). Arrays are time-major:
# (T, N, J) joint data or (T, N, 3) base data, with a (T, N) boolean mask of the steps that count.
# Each returns the per-robot mean over its counted steps, (N,), nan for a robot with none.
# ----------------------------------------------------------------------------------------------


def _masked_mean(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    mask = np.asarray(mask, dtype=bool)
    if values.shape != mask.shape:
        raise ValueError(f"mask shape {mask.shape} does not match values {values.shape}")
    count = mask.sum(axis=0)
    total = np.where(mask, values, 0.0).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


# Per-step kernels, shared by the array functions and the streaming MotionAccumulator.
def _smooth_term(q, q1, q2):
    return ((q - 2.0 * q1 + q2) ** 2).sum(axis=-1)


def _power_term(torques, joint_vel):
    return np.abs(torques * joint_vel).sum(axis=-1)


def _acc_term(base_lin_acc):
    return np.linalg.norm(base_lin_acc, axis=-1)


def e_smooth(q, mask) -> np.ndarray:
    """E_smooth: mean over steps of sum_j (q_t - 2 q_{t-1} + q_{t-2})^2 (joint second difference,
    rad^2 per policy step, as in HoST's evaluation). A step counts only when it and its two
    predecessors are all in the mask, so no difference straddles a reset."""
    q = np.asarray(q, dtype=np.float64)
    mask = np.asarray(mask, dtype=bool)
    return _masked_mean(_smooth_term(q[2:], q[1:-1], q[:-2]), mask[2:] & mask[1:-1] & mask[:-2])


def e_energy(torques, joint_vel, mask) -> np.ndarray:
    """E_engy: mean over steps of sum_j |tau_j * qdot_j| (mechanical joint power, W)."""
    return _masked_mean(_power_term(np.asarray(torques, dtype=np.float64),
                                    np.asarray(joint_vel, dtype=np.float64)), mask)


def e_acc(base_lin_acc, mask) -> np.ndarray:
    """E_acc: mean over steps of ||a_base|| (base linear acceleration, gravity removed, m/s^2)."""
    return _masked_mean(_acc_term(np.asarray(base_lin_acc, dtype=np.float64)), mask)


class MotionAccumulator:
    """Streaming E_smooth / E_acc / E_engy per robot, equal to the array functions on the whole
    trajectory, without storing it (an evaluation run has ~10^6 robot-steps)."""

    def __init__(self, num_robots: int):
        n = num_robots
        self.sums = {k: np.zeros(n) for k in ("e_smooth", "e_acc", "e_engy")}
        self.counts = {k: np.zeros(n, dtype=np.int64) for k in self.sums}
        self._q = [None, None]            # q_{t-1}, q_{t-2}
        self._m = [np.zeros(n, bool), np.zeros(n, bool)]

    def update(self, q, torques, joint_vel, base_lin_acc, mask) -> None:
        """Feed one step of (N, J) / (N, 3) data and the (N,) mask of robots whose step counts."""
        q = np.asarray(q, dtype=np.float64)
        mask = np.asarray(mask, dtype=bool)
        for key, value in (("e_acc", _acc_term(np.asarray(base_lin_acc, dtype=np.float64))),
                           ("e_engy", _power_term(np.asarray(torques, dtype=np.float64),
                                                  np.asarray(joint_vel, dtype=np.float64)))):
            self.sums[key] += np.where(mask, value, 0.0)
            self.counts[key] += mask
        if self._q[1] is not None:
            m3 = mask & self._m[0] & self._m[1]
            self.sums["e_smooth"] += np.where(m3, _smooth_term(q, self._q[0], self._q[1]), 0.0)
            self.counts["e_smooth"] += m3
        self._q = [q.copy(), self._q[0]]
        self._m = [mask.copy(), self._m[0]]

    def result(self) -> dict:
        """{metric: (N,) per-robot mean, nan where a robot had no counted step}."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return {k: np.where(self.counts[k] > 0, self.sums[k] / np.maximum(self.counts[k], 1), np.nan)
                    for k in self.sums}


# ----------------------------------------------------------------------------------------------
# Success detection on stair lanes
# ----------------------------------------------------------------------------------------------

OUTCOME_RUNNING, OUTCOME_SUCCESS, OUTCOME_FELL, OUTCOME_STALLED, OUTCOME_LEFT_LANE = 0, 1, 2, 3, 4
OUTCOME_NAMES = {OUTCOME_RUNNING: "running", OUTCOME_SUCCESS: "success", OUTCOME_FELL: "fell",
                 OUTCOME_STALLED: "stalled", OUTCOME_LEFT_LANE: "left_lane"}


class SuccessDetector:
    """Tracks the first episode of each robot on a stair lane.

    Success: the base x passes `goal_x` (on the top landing) before any termination and within
    `time_limit_steps` (scalar or per robot). A termination (a done that is not a time-out) comes
    first: a fall. The time limit or an env time-out first: a stall. The base leaving its lane
    first: left_lane (it would climb a neighbour's stairs). Once decided, an outcome never changes,
    so the env's automatic resets cannot turn a failure into a success.
    """

    def __init__(self, goal_x, time_limit_steps):
        self.goal_x = np.asarray(goal_x, dtype=np.float64).ravel()
        n = self.goal_x.shape[0]
        self.time_limit_steps = np.broadcast_to(np.asarray(time_limit_steps, dtype=np.int64), (n,))
        self.outcome = np.full(n, OUTCOME_RUNNING, dtype=np.int64)
        self.decided_step = np.full(n, -1, dtype=np.int64)
        self.steps = 0

    def update(self, base_x, done, time_outs, off_lane=None) -> None:
        """Feed one policy step: base x at the end of the step, the env's done and time_outs
        flags, and optionally (N,) bool "base outside its lane". The x of a robot that is done
        is not used (the env has already reset it), so post-reset positions are fine."""
        x = np.asarray(base_x, dtype=np.float64).ravel()
        done = np.asarray(done, dtype=bool).ravel()
        time_outs = np.asarray(time_outs, dtype=bool).ravel()
        off_lane = np.zeros_like(done) if off_lane is None else np.asarray(off_lane, dtype=bool).ravel()
        self.steps += 1
        open_ = self.outcome == OUTCOME_RUNNING
        fell = open_ & done & ~time_outs
        alive = open_ & ~done
        left = alive & off_lane
        success = alive & ~left & (x >= self.goal_x)
        stalled = open_ & ~fell & ~left & ~success & (time_outs | (self.steps >= self.time_limit_steps))
        for mask, code in ((fell, OUTCOME_FELL), (left, OUTCOME_LEFT_LANE),
                           (success, OUTCOME_SUCCESS), (stalled, OUTCOME_STALLED)):
            self.outcome[mask] = code
            self.decided_step[mask] = self.steps

    @property
    def finished(self) -> bool:
        """True once every robot has an outcome."""
        return bool((self.outcome != OUTCOME_RUNNING).all())

    @property
    def active(self) -> np.ndarray:
        """(N,) bool: robots still in their first, undecided episode."""
        return self.outcome == OUTCOME_RUNNING


def detect_success(base_x, done, time_outs, goal_x, time_limit_steps, off_lane=None) -> np.ndarray:
    """Outcome codes (N,) for time-major (T, N) trajectories; see SuccessDetector."""
    base_x = np.asarray(base_x, dtype=np.float64)
    det = SuccessDetector(goal_x, time_limit_steps)
    for t in range(base_x.shape[0]):
        det.update(base_x[t], np.asarray(done)[t], np.asarray(time_outs)[t],
                   None if off_lane is None else np.asarray(off_lane)[t])
    return det.outcome


def mean_std(values) -> dict:
    """{"mean", "std", "n"} over runs, ignoring nan; std is the sample std (ddof=1), None for a
    single run."""
    v = np.asarray(values, dtype=np.float64).ravel()
    v = v[~np.isnan(v)]
    if v.size == 0:
        return {"mean": None, "std": None, "n": 0}
    std = float(v.std(ddof=1)) if v.size > 1 else None
    return {"mean": float(v.mean()), "std": std, "n": int(v.size)}


# ==============================================================================================
# Evaluation protocol (the paper states none; README.md, "Evaluation")
# ==============================================================================================
ROOT = os.path.dirname(os.path.abspath(__file__))
PAPER_RESULTS = os.path.join(ROOT, "paper_results.json")
RESULTS_FORMAT = 1


def _lane(tread, riser, num_steps, riser_noise=0.0, tread_noise=0.0, lip=0.0) -> dict:
    return {"tread": float(tread), "riser": float(riser), "num_steps": int(num_steps),
            "riser_noise": float(riser_noise), "tread_noise": float(tread_noise), "lip": float(lip)}


PROTOCOL = {
    # Table II grid: every (tread, riser) is one lane of straight ascending stairs.
    "treads_m": [0.26, 0.32, 0.35],
    "risers_m": [0.12, 0.16, 0.18, 0.20],
    "num_steps": 10,                 # ascending steps per flight (at least 10)
    "command_vx_m_s": 0.5,           # fixed forward command, heading held at +x (yaw rate 0 without heading mode)
    "goal_past_top_m": 0.5,          # success line: this far onto the top landing
    "time_factor": 2.0,              # time limit = factor x (start-to-goal distance / command)
    "motion_window_before_m": 0.5,   # motion metrics count from this far before the first riser
    # Table V style scenes (the paper's real-world tests, commands from §IV-D).
    "table5": {
        "irregular_16cm": {"lane": _lane(0.30, 0.16, 10, riser_noise=0.008, tread_noise=0.005, lip=0.01),
                           "command_vx_m_s": 0.3, "friction": [0.55, 0.75]},
        "flight_20cm": {"lane": _lane(0.30, 0.20, 13), "command_vx_m_s": 0.2, "friction": [0.2, 0.4]},
    },
    # Flat-ground tracking: training commands, one 20 s episode per robot.
    "flat": {"episode_s": 20.0},
    # Representation probe (Table I, PCA figure).
    "probe": {"risers_m": [round(0.02 * k, 2) for k in range(11)], "tread_m": 0.30, "num_steps": 10,
              "start_before_first_riser_m": 0.3, "window_before_first_riser_m": 0.5,
              "sample_every_steps": 2, "train_frac": 0.7, "ridge_alpha": 1e-3},
}

# Checkpoint variant (dynawm.variant_name) -> key of the paper's rows in paper_results.json.
PAPER_KEYS = {"dynawm-res-mt": "ours", "dynawm-off-mt": "wo_wm", "dynawm-res-nomt": "wo_mt",
              "rma": "rma", "cts": "cts", "robust": "robust"}

# Randomization ranges neutralized when only friction is drawn (probe, Table V scenes).
_NEUTRAL_RANGES = {"added_base_mass": 0.0, "com_x": 0.0, "com_y": 0.0, "com_z": 0.0, "kp_factor": 1.0,
                   "kd_factor": 1.0, "motor_strength": 1.0, "init_joint_factor": 1.0}


class EvalError(Exception):
    """A user-facing failure, printed as one line without a traceback."""


def load_paper_results() -> dict:
    """The paper's published numbers (Tables I, II, V)."""
    with open(PAPER_RESULTS) as f:
        return json.load(f)


def method_label(variant: str, paper: dict) -> str:
    """The paper's name for a variant where it has one (e.g. 'Ours (w/o MT)'), else the variant."""
    key = PAPER_KEYS.get(variant)
    return paper["methods"][key] if key else variant


# ----------------------------------------------------------------------------------------------
# Checkpoint, policy and environment
# ----------------------------------------------------------------------------------------------
def load_agent(path: str):
    """(cfg, agent, ckpt) via dynawm.load_checkpoint, with every failure as an EvalError."""
    import dynawm
    from env import upgrade_config
    try:
        cfg, agent, ckpt = dynawm.load_checkpoint(path, device="cpu")
        ckpt["config"] = cfg = upgrade_config(cfg)[0]    # keys added since it was written: env.LEGACY_VALUES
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
    """obs dict -> (N, 8) float32 deterministic actions of the chosen policy."""
    import torch

    @torch.no_grad()
    def act(obs: dict) -> np.ndarray:
        o = torch.from_numpy(obs["obs"])
        if policy == "teacher":
            a = agent.act_teacher(torch.from_numpy(obs["privileged"]), o)
        else:
            a = agent.act_student(torch.from_numpy(obs["obs_history"]), o)
        return a.numpy().astype(np.float32)

    return act


def stairs_scene() -> dict:
    """The evaluation stairs layout (lane width, run-up, start, landing, sample spacing): the env's
    current defaults, so that every checkpoint is tested on the same stairs whatever its config."""
    import env as envmod
    return copy.deepcopy(envmod.default_env_config()["terrain"]["stairs"])


def _with_overrides(c: dict, overrides) -> dict:
    """An env config with `--set env.KEY=VALUE` overrides applied; a bad key is an EvalError."""
    import env as envmod
    if not overrides:
        return c
    try:
        return envmod.apply_overrides({"env": c}, list(overrides))["env"]
    except envmod.ConfigError as e:
        raise EvalError(str(e)) from None


def scene_env_cfg(cfg_env: dict, lanes: list, command_vx: float, episode_s: float, friction=None,
                  noise: bool = False, randomize: bool = False, overrides=(), start_x=None) -> dict:
    """The checkpoint's env config turned into an evaluation scene: stairs lanes, fixed forward
    command (and heading +x where the checkpoint trained on heading commands), no curriculum;
    noise and randomization off unless asked; `friction` = [lo, hi] draws only friction (the other
    randomized parameters held at their nominal values); `start_x` moves the spawn point along the run-up."""
    c = copy.deepcopy(cfg_env)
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


def make_env(cfg_env: dict, num_envs: int, seed: int, ckpt: dict):
    """Build the env and check that it is the one the checkpoint was trained for.

    The stall termination is switched off: it is a training aid of the stairs-practice stages (not in the paper),
    and a test that kept it would end a robot that stops for termination.stall_time_s as a fall, where the
    protocol calls it stalled at the time limit and gives it the whole time to climb (README "Correction").
    """
    import env as envmod
    cfg_env = {**cfg_env, "termination": {**cfg_env["termination"], "stall_time_s": 0.0}}
    try:
        env = envmod.WheelLeggedEnv(cfg_env, num_envs, seed=seed)
    except envmod.ConfigError as e:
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


def run_stairs(agent, policy: str, ckpt: dict, cfg_env: dict, lanes: list, agents_per_lane: int,
               command_vx: float, seed: int, friction=None, noise=False, randomize=False, overrides=(),
               max_time_s=None, on_step=None) -> dict:
    """Run agents_per_lane robots on each lane until every robot's first episode is decided.

    Returns per robot: lane index, outcome code, decision time (s), and the motion metrics over the
    climb window [first riser - motion_window_before_m, goal line], pre-termination steps only.
    `max_time_s` caps every time limit (--quick). `on_step(env)` is called after every step (video).
    """
    p = PROTOCOL
    v = float(command_vx)
    scene = stairs_scene()
    longest = max(_nominal_distance(scene, ln, scene["start_x"], p["goal_past_top_m"]) for ln in lanes)
    episode_s = p["time_factor"] * longest / v * 1.1 + 1.0  # the env's own time-out never comes first
    c = scene_env_cfg(cfg_env, lanes, v, episode_s, friction, noise, randomize, overrides)
    n = len(lanes) * agents_per_lane
    env = make_env(c, n, seed, ckpt)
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
    while not det.finished:
        active = det.active
        obs, _, done, info = env.step(act(obs))
        x = env.base_pos[:, 0]
        in_window = active & ~done & (x >= window_lo) & (x < goal)
        motion.update(env.joint_pos, env.torques, env.joint_vel, env.base_lin_acc, in_window)
        det.update(x, done, info["time_outs"], np.abs(env.base_pos[:, 1] - y0) > half_lane)
        if on_step is not None:
            on_step(env)
    return {"lane": env.terrain_type.copy(), "outcome": det.outcome.copy(),
            "time_s": det.decided_step * env.dt, "motion": motion.result()}


def run_reference_hop(agent, ckpt: dict, cfg_env: dict, risers: list, agents_per_lane: int, seed: int,
                      noise=False, overrides=(), tread=0.32, num_steps=6, command_vx=0.4, episode_s=14.0,
                      mixes=(1.0,)) -> dict:
    """Play the config's reference hop over the teacher on box stairs, one lane per riser: the teacher drives
    (wheels, abad) and the hips and knees follow env.hop_ref_actions near each riser. A check that the
    stairs_hop_ref aid rewards a motion that climbs at all; not a policy. With mixes other than 1 the robots
    execute the training's action mix (1 - β_mix)·a + β_mix·a_ref there instead (dynawm.DynaWM.collect), one
    group of agents_per_lane robots per (β_mix, riser): how much of the reference the policy still needs.
    Per robot, over its first episode: lane, β_mix, the highest tread reached with both wheels on it
    (0..num_steps), whether it fell (before its base came within 0.5 m of the top landing's end, where its
    trial ends), and on the step before the fall its projected gravity along the base x
    (> 0: pitched nose-down) and its speed up the stairs (world x, m/s, an exponential mean over the last
    ~0.5 s, so that the tip itself weighs little)."""
    lanes = [_lane(tread, h, num_steps) for h in risers]
    c = scene_env_cfg(cfg_env, lanes, command_vx, episode_s, noise=noise, overrides=overrides)
    n = len(lanes) * len(mixes) * agents_per_lane
    env = make_env(c, n, seed, ckpt)
    act = make_actor(agent, choose_policy(agent, "teacher"))
    rw = env.cfg["rewards"]
    lane = env.terrain_type.copy()                       # robots alternate lanes (i % lanes), then mixes
    mix = np.asarray(mixes, dtype=float)[(np.arange(n) // len(lanes)) % len(mixes)]
    riser = np.asarray(risers, dtype=float)[lane]
    first_riser = np.broadcast_to(env.stairs_start_x, (n,))
    reached, fell, alive = np.zeros(n, np.int64), np.zeros(n, bool), np.ones(n, bool)
    fall_gx, fall_vx, vx = np.full(n, np.nan), np.full(n, np.nan), np.zeros(n)
    obs = env.reset()
    for _ in range(int(episode_s / env.dt) - 1):
        ref = env.hop_ref_actions()                      # NaN outside the zones: the teacher's action stays
        a = act(obs)
        a = np.where(np.isnan(ref), a, (1.0 - mix[:, None]) * a + mix[:, None] * ref).astype(np.float32)
        vx += (env.dt / 0.5) * (env.last_base_vel_w[:, 0] - vx)   # world velocity of the latest step
        gx = env.projected_gravity[:, 0].copy()          # taken before the step: a fallen robot is reset in it
        obs, _, done, info = env.step(a)
        falls = alive & done & ~info["time_outs"]
        fall_gx, fall_vx = np.where(falls, gx, fall_gx), np.where(falls, vx, fall_vx)
        fell |= falls
        alive &= ~done
        # past the top landing's end the trial is over: a robot driving on would drop off its edge (at 1.5-2.7x
        # the command, hopping robots got there within the 14 s), and that drop is not a fall on the stairs
        alive &= env.base_pos[:, 0] < env.stairs_end_x - 0.5
        # a tread k is reached when both wheels' bottoms stand at k risers (+-2 cm) past its riser
        h = env.wheel_pos_w[:, :, 2] - env.wheel_radius
        k = np.clip(np.round(h / riser[:, None]).min(1), 0, num_steps).astype(np.int64)
        past = env.wheel_pos_w[:, :, 0].min(1) > first_riser + (k - 1) * tread
        level = (np.abs(h - (k * riser)[:, None]) < 0.02).all(1)
        reached = np.where(alive & past & level, np.maximum(reached, k), reached)
    return {"lane": lane, "mix": mix, "riser": riser, "treads": reached, "fell": fell, "fall_gx": fall_gx,
            "fall_vx": fall_vx, "num_steps": num_steps, "tread": tread, "command_vx": command_vx,
            "zones": list(rw["hop_ref_zones"]), "knee": list(rw["hop_ref_knee"]), "lean": list(rw["hop_ref_lean"])}


def run_flat(agent, policy: str, ckpt: dict, cfg_env: dict, num_agents: int, seed: int, noise=False,
             randomize=False, overrides=(), max_time_s=None) -> dict:
    """Flat-ground command tracking: each robot's first episode under the training command ranges.

    Returns the mean over robots and steps of the two tracking terms' values (Table III's exp
    kernels: 1 is perfect tracking, so these are fractions of their maximum) and the percentage of
    robots whose episode ended in a termination rather than the time limit.
    """
    c = copy.deepcopy(cfg_env)
    c["terrain"]["mode"] = "flat"
    c["terrain"]["curriculum"] = False
    c["terrain"]["stairs"] = stairs_scene()   # unused on flat ground; current keys, so --set env.terrain.stairs.* applies
    c["episode_length_s"] = float(min(PROTOCOL["flat"]["episode_s"], max_time_s or np.inf))
    c["observation"]["noise"]["enabled"] = bool(noise)
    c["randomization"]["enabled"] = bool(randomize)
    c = _with_overrides(c, overrides)
    env = make_env(c, num_agents, seed, ckpt)
    act = make_actor(agent, policy)
    obs = env.reset()
    active, fell = np.ones(num_agents, bool), np.zeros(num_agents, bool)
    lin, ang, steps = np.zeros(num_agents), np.zeros(num_agents), np.zeros(num_agents)
    while active.any():
        obs, _, done, info = env.step(act(obs))
        live = active & ~done          # the state after a done belongs to the next episode
        lin += np.where(live, env._reward_tracking_lin_vel(), 0.0)
        ang += np.where(live, env._reward_tracking_ang_vel(), 0.0)
        steps += live
        fell |= active & done & ~info["time_outs"]
        active &= ~done
    steps = np.maximum(steps, 1)
    return {"tracking_lin_vel": float(np.mean(lin / steps)), "tracking_ang_vel": float(np.mean(ang / steps)),
            "fell": 100.0 * float(fell.mean())}


def run_probe(agent, policy: str, ckpt: dict, cfg_env: dict, num_agents: int, seed: int, noise=False,
              randomize=False, overrides=(), max_time_s=None) -> dict:
    """Latents of both encoders on the same steps, on lanes with risers 0-0.20 m and friction
    from the checkpoint's training range. Samples: every k-th step, robots on the flight
    (from window_before_first_riser_m before the first riser to the top landing), not done."""
    import torch
    pp, p = PROTOCOL["probe"], PROTOCOL
    lanes = [_lane(pp["tread_m"], r, pp["num_steps"]) for r in pp["risers_m"]]
    per_lane = max(1, int(round(num_agents / len(lanes))))
    scene = stairs_scene()
    start_x = scene["run_up"] - pp["start_before_first_riser_m"]
    v = p["command_vx_m_s"]
    dist = _nominal_distance(scene, lanes[0], start_x, p["goal_past_top_m"])
    dt = cfg_env["sim"]["dt"] * cfg_env["sim"]["decimation"]
    steps = int(math.ceil(p["time_factor"] * dist / v / dt))
    if max_time_s is not None:
        steps = min(steps, int(math.ceil(max_time_s / dt)))
    c = scene_env_cfg(cfg_env, lanes, v, steps * dt + 1.0, cfg_env["randomization"]["friction"], noise, randomize,
                      overrides, start_x=start_x)
    n = len(lanes) * per_lane
    env = make_env(c, n, seed, ckpt)
    act = make_actor(agent, policy)
    obs = env.reset()
    out = {k: [] for k in ("teacher", "student", "height", "friction", "agent", "step")}
    for t in range(steps):
        obs, _, done, _ = env.step(act(obs))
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
    return res


def representation_metrics(samples: dict) -> dict:
    """Table I metrics of one run's probe samples; None where there are too few samples."""
    pp = PROTOCOL["probe"]
    out = {"num_samples": int(len(samples["height"]))}
    enough = out["num_samples"] >= 10 and len(np.unique(samples["agent"])) >= 2
    for enc in ("teacher", "student"):
        z = samples.get(enc)
        if z is None:
            continue
        m = {}
        for target in ("height", "friction"):
            y = samples[target]
            m[target] = {
                "pc_corr": pc_correlation(z, y) if enough else None,
                "linear_probe": (linear_probe_r2(z, y, groups=samples["agent"], train_frac=pp["train_frac"],
                                                 alpha=pp["ridge_alpha"]) if enough else None)}
        m["effective_rank"] = effective_rank(z) if enough else None
        m["singular_values"] = singular_values(z).tolist() if enough else None
        out[enc] = m
    if samples.get("teacher") is not None and samples.get("student") is not None:
        rho = cca(samples["student"], samples["teacher"]) if enough else None
        out["cca"] = {"first": float(rho[0]) if enough else None, "mean": float(rho.mean()) if enough else None,
                      "all": rho.tolist() if enough else None}
    return out


def _nan(x):
    return np.nan if x is None else x


def aggregate_representation(per_run: list) -> dict:
    """Mean +- std over runs of every Table I number."""
    first = per_run[0]
    out = {"num_samples_per_run": [r["num_samples"] for r in per_run]}
    for enc in ("teacher", "student"):
        if enc not in first:
            continue
        e = {t: {k: mean_std([_nan(r[enc][t][k]) for r in per_run]) for k in ("pc_corr", "linear_probe")}
             for t in ("height", "friction")}
        e["effective_rank"] = mean_std([_nan(r[enc]["effective_rank"]) for r in per_run])
        spectra = [r[enc]["singular_values"] for r in per_run if r[enc]["singular_values"] is not None]
        e["singular_values_mean"] = np.mean(spectra, axis=0).tolist() if spectra else None
        out[enc] = e
    if "cca" in first:
        out["cca"] = {k: mean_std([_nan(r["cca"][k]) for r in per_run]) for k in ("first", "mean")}
    return out


def _rate(outcomes: np.ndarray, code: int) -> float:
    return 100.0 * float(np.mean(outcomes == code)) if outcomes.size else np.nan


def _nanmean(x) -> float:
    x = np.asarray(x, dtype=np.float64)
    return float(np.nanmean(x)) if np.isfinite(x).any() else np.nan


def stairs_cell(runs: list, select) -> dict:
    """Success/failure rates (%) and motion metrics, mean +- std over runs, of the robots that
    `select(run) -> mask` picks in each run."""
    cell = {}
    for code in (OUTCOME_SUCCESS, OUTCOME_FELL, OUTCOME_STALLED, OUTCOME_LEFT_LANE):
        vals = [_rate(r["outcome"][select(r)], code) for r in runs]
        cell[OUTCOME_NAMES[code]] = mean_std(vals)
        if code == OUTCOME_SUCCESS:
            cell["success_per_run"] = vals
    for k in ("e_smooth", "e_acc", "e_engy"):
        cell[k] = mean_std([_nanmean(r["motion"][k][select(r)]) for r in runs])
    cell["time_to_goal_s"] = mean_std([_nanmean(np.where(r["outcome"] == OUTCOME_SUCCESS, r["time_s"], np.nan)
                                                [select(r)]) for r in runs])
    cell["robots_per_run"] = int(select(runs[0]).sum())
    return cell


def grid_lanes(risers: list) -> list:
    """Lanes of the Table II grid at these risers (m), tread-major."""
    return [_lane(t, r, PROTOCOL["num_steps"]) for t in PROTOCOL["treads_m"] for r in risers]


def grid_risers(results: dict) -> list:
    """The risers (m) of a result's Table II grid (older results.json: the paper's)."""
    return results["protocol"].get("risers_m", PROTOCOL["risers_m"])


def evaluate_checkpoint(path: str, runs: int = 5, agents: int = 150, policy: str | None = None, seed: int = 0,
                        noise: bool = False, randomize: bool = False, overrides=(), max_time_s=None, log=print,
                        risers=None, probe_only: bool = False, flat_only: bool = False):
    """Run the whole protocol on one checkpoint. Returns (results dict, probe samples per run).

    `max_time_s` caps every episode (--quick: a smoke test of the pipeline, not the paper's protocol).
    `risers` (m) replaces Table II's risers, e.g. lower ones for a policy still on the curriculum.
    `probe_only` runs only the representation probe (Table I, PCA): the results then hold no
    "success", "table5" or "flat" entries. `flat_only` runs only the flat-ground tracking test: the
    results hold "flat" and no "success", "table5" or "representation", and no probe samples come back.
    Each section draws its own seeds, so a section run alone gives the numbers of the full protocol.
    """
    if probe_only and flat_only:
        raise ValueError("probe_only and flat_only exclude each other")
    risers = [float(h) for h in (PROTOCOL["risers_m"] if risers is None else risers)]
    cfg, agent, ckpt = load_agent(path)
    policy = choose_policy(agent, policy)
    paper = load_paper_results()
    variant = ckpt["variant"]
    cfg_env = cfg["env"]
    kw = dict(noise=noise, randomize=randomize, overrides=overrides, max_time_s=max_time_s)
    lanes = grid_lanes(risers)
    grid_runs, t5_runs, probe_runs, flat_runs = [], {k: [] for k in PROTOCOL["table5"]}, [], []
    t_start = time.time()
    for r in range(runs):
        s = seed + 1000 * r
        if not probe_only:
            flat_runs.append(run_flat(agent, policy, ckpt, cfg_env, agents, s + 3, **kw))
            log(f"run {r + 1}/{runs}: flat-ground tracking done ({time.time() - t_start:.0f} s)")
        if not (probe_only or flat_only):
            grid_runs.append(run_stairs(agent, policy, ckpt, cfg_env, lanes, agents, PROTOCOL["command_vx_m_s"], s,
                                        **kw))
            log(f"run {r + 1}/{runs}: stairs grid done ({time.time() - t_start:.0f} s)")
            for name, sc in PROTOCOL["table5"].items():
                t5_runs[name].append(run_stairs(agent, policy, ckpt, cfg_env, [sc["lane"]], agents,
                                                sc["command_vx_m_s"], s + 1, friction=sc["friction"], **kw))
            log(f"run {r + 1}/{runs}: Table V scenes done ({time.time() - t_start:.0f} s)")
        if not flat_only:
            probe_runs.append(run_probe(agent, policy, ckpt, cfg_env, agents, s + 2, **kw))
            log(f"run {r + 1}/{runs}: representation probe done, {len(probe_runs[-1]['height'])} samples "
                f"({time.time() - t_start:.0f} s)")

    results = {
        "format_version": RESULTS_FORMAT,
        "checkpoint": os.path.abspath(path),
        "variant": variant,
        "method": agent.method,
        "method_label": method_label(variant, paper),
        "paper_key": PAPER_KEYS.get(variant),
        "iteration": int(ckpt.get("iteration", -1)),
        "policy": policy,
        "robot": robot_signature(ckpt),
        "protocol": {**copy.deepcopy(PROTOCOL), "risers_m": risers, "runs": runs, "agents_per_lane": agents, "seed": seed,
                     "noise": noise, "randomization": randomize, "overrides": list(overrides),
                     "max_time_s": max_time_s, "probe_only": probe_only, "flat_only": flat_only,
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
    if grid_runs:
        grid = []
        for i, ln in enumerate(lanes):
            cell = stairs_cell(grid_runs, lambda run, i=i: run["lane"] == i)
            grid.append({"tread": ln["tread"], "riser": ln["riser"], **cell})
        by_riser = {f"{rz:.2f}": stairs_cell(grid_runs, lambda run, rz=rz: np.isin(
            run["lane"], [i for i, ln in enumerate(lanes) if ln["riser"] == rz])) for rz in risers}
        table5 = {}
        for name, sc in PROTOCOL["table5"].items():
            table5[name] = {**stairs_cell(t5_runs[name], lambda run: np.ones(run["lane"].size, bool)),
                            "lane": sc["lane"], "command_vx_m_s": sc["command_vx_m_s"], "friction": sc["friction"]}
        results.update({"success": {"grid": grid, "by_riser": by_riser}, "table5": table5})
    results["wall_time_s"] = round(time.time() - t_start, 1)
    return results, probe_runs


def robot_signature(ckpt: dict) -> dict:
    """What makes two checkpoints the same robot: action/observation interface and actuation."""
    env_cfg = ckpt["config"]["env"]
    return {"obs_layout": [[str(n), int(k)] for n, k in ckpt["obs_layout"]],
            "privileged_layout": [[str(n), int(k)] for n, k in ckpt["privileged_layout"]],
            "num_actions": int(ckpt["num_actions"]),
            "control": copy.deepcopy(env_cfg["control"]),
            "wheel_shape": env_cfg["sim"].get("wheel_shape"),
            "sim_dt": env_cfg["sim"]["dt"], "decimation": env_cfg["sim"]["decimation"],
            "robot_sha1": ckpt.get("robot_sha1")}          # absent in checkpoints older than the field


def check_same_robot(results_list: list) -> None:
    """--compare needs one robot: the first differing field is named."""
    ref = results_list[0]
    for other in results_list[1:]:
        for key in ref["robot"]:
            if key == "robot_sha1" and None in (ref["robot"][key], other["robot"].get(key)):
                continue                                 # an older checkpoint: nothing to compare
            if ref["robot"][key] != other["robot"].get(key):
                raise EvalError(f"--compare needs checkpoints of the same robot: '{key}' differs between "
                                f"{ref['checkpoint']} and {other['checkpoint']}")


# ----------------------------------------------------------------------------------------------
# Output: results.json, tables.md, figures
# ----------------------------------------------------------------------------------------------
def _json_default(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(f"not JSON serializable: {type(x).__name__}")


def _clean_nan(x):
    """nan/inf -> None, recursively, so results.json is strict JSON."""
    if isinstance(x, dict):
        return {k: _clean_nan(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean_nan(v) for v in x]
    if isinstance(x, (float, np.floating)) and not np.isfinite(x):
        return None
    return x


def write_json(path: str, obj) -> None:
    """Strict JSON (nan written as null)."""
    with open(path, "w") as f:
        json.dump(_clean_nan(json.loads(json.dumps(obj, default=_json_default))), f, indent=1)


def _fmt(ms: dict | None, digits: int, spec: str = "f") -> str:
    """mean ± std with `digits` decimals (spec "f") or significant digits in scientific notation ("e")."""
    if not ms or ms.get("mean") is None:
        return "–"
    if ms.get("std") is None:
        return f"{ms['mean']:.{digits}{spec}}"
    return f"{ms['mean']:.{digits}{spec}} ± {ms['std']:.{digits}{spec}}"


def _fmt_paper(pair, digits: int) -> str:
    return "–" if pair is None else f"{pair[0]:.{digits}f} ± {pair[1]:.{digits}f}"


def _paper_row(paper: dict, *keys):
    node = paper
    for k in keys:
        if not isinstance(node, dict) or k not in node:
            return None
        node = node[k]
    return node


def _with_stairs(results_list: list) -> list:
    """The results that hold the stairs grid and Table V (neither --probe-only nor --flat-only ones)."""
    return [r for r in results_list if "success" in r]


def tables_markdown(results_list: list, paper: dict) -> str:
    """Tables I and II in the paper's layout (mean ± std over runs), plus the collapse
    diagnostics, the Table V style scenes and motion quality per riser; the paper's published
    numbers sit in reference columns where the paper has that method."""
    out = ["# DynaWM evaluation", ""]
    for r in results_list:
        pr = r["protocol"]
        out.append(f"- **{r['method_label']}** (`{r['variant']}`, iteration {r['iteration']}, policy {r['policy']}): "
                   f"`{r['checkpoint']}`; {pr['runs']} run{'s' if pr['runs'] != 1 else ''} x {pr['agents_per_lane']} agents"
                   + ("; **quick mode: episodes capped at %.0f s, not the paper protocol**" % pr["max_time_s"]
                      if pr.get("max_time_s") else "")
                   + ("; representation probe only (--probe-only)" if pr.get("probe_only") else "")
                   + ("; flat-ground test only (--flat-only)" if pr.get("flat_only") else ""))
    out += ["", "Mean ± std over runs (std omitted for a single run). Paper columns: the published numbers "
            "(paper_results.json); protocol in README.md, \"Evaluation\".", ""]

    probed = [r for r in results_list if "representation" in r]     # none in --flat-only results
    if probed:
        out += _representation_tables(probed, paper)

    full = _with_stairs(results_list)
    if not full:
        out += _flat_table(results_list) + [""]   # a --flat-only result holds nothing else
        return "\n".join(out)
    risers = _common_risers(full)
    paper_risers = [h / 100 for h in paper.get("table2", {}).get("risers_cm", [])]
    out += ["", "## Table II: success rate (%) ↑", "",
            "| Method | Step width | " + " | ".join(f"{100 * h:.0f} cm" for h in risers) + " | "
            + " | ".join(f"Paper {100 * h:.0f}" for h in risers) + " |",
            "|---|---|" + "---|" * (2 * len(risers))]
    for r in full:
        cells = {(c["tread"], c["riser"]): c for c in r["success"]["grid"]}
        pk = r.get("paper_key")
        for tread in sorted(PROTOCOL["treads_m"], reverse=True):  # the paper lists 35, 32, 26 cm
            ours = [_fmt(cells[(tread, h)]["success"], 1) for h in risers]
            ref = _paper_row(paper, "table2", "success", pk, f"{100 * tread:.0f}") if pk else None
            refs = [_fmt_paper(_at_riser(ref, paper_risers, h), 1) for h in risers]
            out.append(f"| {r['method_label']} | {100 * tread:.0f} cm | " + " | ".join(ours) + " | "
                       + " | ".join(refs) + " |")

    flat = _flat_table(results_list)
    out += [""] + flat if flat else []

    out += ["", "## Table V style scenes (simulated; the paper's were on the real robot, 5 trials)", "",
            "| Scene | Method | Riser (cm) | Friction | Command (m/s) | Success (%) | E_smooth ↓ | E_acc ↓ | E_engy ↓ "
            "| Paper success | Paper E_smooth |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name in PROTOCOL["table5"]:
        for r in full:
            sc = r["table5"][name]
            ln = sc["lane"]
            pk = r.get("paper_key")
            ref = _paper_row(paper, "table5", name, pk) if pk else None
            rs = f"{ref['success'][0]}/{ref['success'][1]}" if ref else "–"
            re_ = _fmt_paper(ref["e_smooth"], 2) if ref else "–"
            riser = f"{100 * ln['riser']:.0f}" + (f" ± {100 * ln['riser_noise']:.1f}" if ln["riser_noise"] else "")
            out.append(f"| {name} | {r['method_label']} | {riser} | U({sc['friction'][0]}, {sc['friction'][1]}) | "
                       f"{sc['command_vx_m_s']} | {_fmt(sc['success'], 1)} | {_fmt(sc['e_smooth'], 2, 'e')} | "
                       f"{_fmt(sc['e_acc'], 2)} | {_fmt(sc['e_engy'], 1)} | {rs} | {re_} |")

    out += ["", "## Motion quality per riser height (all treads; Fig. \"motion quality\")", "",
            "| Method | Riser (cm) | Success (%) | Fell (%) | Stalled (%) | Left lane (%) | E_smooth (rad², per step) ↓ "
            "| E_acc (m/s²) ↓ | E_engy (W) ↓ |", "|---|---|---|---|---|---|---|---|---|"]
    for r in full:
        for h in risers:
            c = r["success"]["by_riser"][f"{h:.2f}"]
            out.append(f"| {r['method_label']} | {100 * h:.0f} | {_fmt(c['success'], 1)} | {_fmt(c['fell'], 1)} | "
                       f"{_fmt(c['stalled'], 1)} | {_fmt(c['left_lane'], 1)} | {_fmt(c['e_smooth'], 2, 'e')} | "
                       f"{_fmt(c['e_acc'], 2)} | {_fmt(c['e_engy'], 1)} |")
    out.append("")
    return "\n".join(out)


def _representation_tables(probed: list, paper: dict) -> list:
    """Lines of Table I and the dimensional-collapse diagnostics, one row per result and encoder."""
    out = ["## Table I: representations (PCA analysis)", "",
            "| Target | Encoder | PC-Corr. ↑ | Linear Prob. ↑ | CCA ↑ | Paper PC-Corr. | Paper Linear Prob. | Paper CCA |",
            "|---|---|---|---|---|---|---|---|"]
    for target, tname in (("height", "Height"), ("friction", "Friction")):
        for enc, ename in (("teacher", "Tea."), ("student", "Stu.")):
            for r in probed:
                rep = r["representation"]
                if enc not in rep:
                    continue
                cca_ = _fmt(rep.get("cca", {}).get("first"), 2) if enc == "student" else "–"
                pk = r.get("paper_key")
                ref = _paper_row(paper, "table1", target, enc, pk) if pk else None
                ref = ref or {}
                out.append(f"| {tname} | {ename} ({r['method_label']}) | {_fmt(rep[enc][target]['pc_corr'], 2)} | "
                           f"{_fmt(rep[enc][target]['linear_probe'], 2)} | {cca_} | "
                           f"{_fmt_paper(ref.get('pc_corr'), 2)} | {_fmt_paper(ref.get('linear_probe'), 2)} | "
                           f"{_fmt_paper(ref.get('cca'), 2)} |")
    out += ["", "CCA: first canonical correlation between student and teacher latents (the paper's "
            "\"maximum correlation\"); it does not depend on the target, so both blocks show the same value.", ""]

    out += ["## Dimensional-collapse diagnostics (not in the paper)", "",
            "| Encoder | Effective rank ↑ | CCA first | CCA mean over components ↑ | Top-5 singular values (share of total) | Samples per run |",
            "|---|---|---|---|---|---|"]
    for r in probed:
        rep = r["representation"]
        for enc, ename in (("teacher", "Tea."), ("student", "Stu.")):
            if enc not in rep:
                continue
            sv = rep[enc]["singular_values_mean"]
            share = ", ".join(f"{v / sum(sv):.2f}" for v in sv[:5]) if sv and sum(sv) > 0 else "–"
            c = rep.get("cca", {}) if enc == "student" else {}
            out.append(f"| {ename} ({r['method_label']}) | {_fmt(rep[enc]['effective_rank'], 2)} | "
                       f"{_fmt(c.get('first'), 2)} | {_fmt(c.get('mean'), 2)} | {share} | "
                       f"{', '.join(str(n) for n in rep['num_samples_per_run'])} |")
    return out


def _flat_table(results_list: list) -> list:
    """Lines of the flat-ground tracking table, one row per result that holds a flat-ground test."""
    rows = [r for r in results_list if "flat" in r]
    if not rows:
        return []
    out = ["## Flat-ground tracking (training commands, one 20 s episode per robot)", "",
           "| Method | v_x tracking (fraction of max) ↑ | ω_z tracking (fraction of max) ↑ | Fell (%) ↓ |",
           "|---|---|---|---|"]
    for r in rows:
        f = r["flat"]
        out.append(f"| {r['method_label']} | {_fmt(f['tracking_lin_vel'], 3)} | {_fmt(f['tracking_ang_vel'], 3)} | "
                   f"{_fmt(f['fell'], 1)} |")
    return out


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def plot_pca(samples: dict, encoder: str, path: str, title: str, max_points: int = 5000, seed: int = 0) -> None:
    """PC1 x PC2 scatter of one encoder's probe latents, coloured by height and by friction."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    z = samples[encoder]
    n = len(samples["height"])
    if n >= 3:
        idx = np.random.default_rng(seed).permutation(n)[:max_points]
        scores, _, var = pca(z, 2)
        frac = var / max(np.var(z - z.mean(0), axis=0, ddof=1).sum(), 1e-300)
        for ax, key, cmap, label in ((axes[0], "height", "viridis", "riser height (m)"),
                                     (axes[1], "friction", "plasma", "friction coefficient")):
            sc = ax.scatter(scores[idx, 0], scores[idx, 1] if scores.shape[1] > 1 else 0 * idx,
                            c=samples[key][idx], cmap=cmap, s=4, alpha=0.7)
            fig.colorbar(sc, ax=ax, label=label)
            ax.set_xlabel(f"PC1 ({100 * frac[0]:.0f}% var)")
            ax.set_ylabel(f"PC2 ({100 * frac[1]:.0f}% var)" if len(frac) > 1 else "PC2")
            r = pc_correlation(z, samples[key])
            ax.set_title(f"coloured by {key}: PC-Corr {r:.2f}")
    else:
        for ax in axes:
            ax.text(0.5, 0.5, "too few probe samples", ha="center", va="center", transform=ax.transAxes)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _errorbar(ax, xs, cells, key, label, scale=1.0):
    m = [np.nan if c[key]["mean"] is None else c[key]["mean"] * scale for c in cells]
    s = [0.0 if c[key]["std"] is None else c[key]["std"] * scale for c in cells]
    ax.errorbar(xs, m, yerr=s, marker="o", capsize=3, label=label)


def _common_risers(results_list: list) -> list:
    """The grid risers shared by every result; different grids cannot share one table."""
    risers = grid_risers(results_list[0])
    for r in results_list[1:]:
        if len(grid_risers(r)) != len(risers) or not np.allclose(grid_risers(r), risers):
            raise EvalError(f"results have different Table II risers: {risers} and {grid_risers(r)} "
                            f"({r['checkpoint']}); evaluate them with the same --risers")
    return risers


def _at_riser(ref, paper_risers: list, h: float):
    """The paper's value at riser h (None where the paper has no such riser or no row)."""
    if not ref:
        return None
    hits = [i for i, ph in enumerate(paper_risers) if abs(ph - h) < 1e-6]
    return ref[hits[0]] if hits else None


def plot_success(results_list: list, path: str) -> None:
    """Success rate against riser height: one line per tread (single method) or per method."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 4))
    risers = _common_risers(results_list)
    xs = [100 * h for h in risers]
    if len(results_list) == 1:
        r = results_list[0]
        for tread in sorted(PROTOCOL["treads_m"], reverse=True):
            cells = [next(c for c in r["success"]["grid"] if c["tread"] == tread and c["riser"] == h) for h in risers]
            _errorbar(ax, xs, cells, "success", f"tread {100 * tread:.0f} cm")
        ax.set_title(r["method_label"])
    else:
        for r in results_list:
            _errorbar(ax, xs, [r["success"]["by_riser"][f"{h:.2f}"] for h in risers], "success", r["method_label"])
        ax.set_title("all treads")
    ax.set_xlabel("riser height (cm)")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(-5, 105)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_motion(results_list: list, path: str) -> None:
    """E_smooth, E_acc, E_engy against riser height, one line per method."""
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    risers = _common_risers(results_list)
    xs = [100 * h for h in risers]
    for ax, key, ylabel in ((axes[0], "e_smooth", "E_smooth (rad² per step)"), (axes[1], "e_acc", "E_acc (m/s²)"),
                            (axes[2], "e_engy", "E_engy (W)")):
        for r in results_list:
            _errorbar(ax, xs, [r["success"]["by_riser"][f"{h:.2f}"] for h in risers], key, r["method_label"])
        ax.set_xlabel("riser height (cm)")
        ax.set_ylabel(ylabel)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_spectrum(results_list: list, path: str) -> None:
    """Normalized singular-value spectra of the probe latents (log scale): collapse shows as a
    spectrum that drops after a few components."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 4))
    for r in results_list:
        for enc, style in (("teacher", "--"), ("student", "-")):
            sv = r.get("representation", {}).get(enc, {}).get("singular_values_mean")
            if sv and sum(sv) > 0:
                sv = np.asarray(sv)
                ax.semilogy(np.arange(1, sv.size + 1), sv / sv.sum(), style, marker=".",
                            label=f"{enc} ({r['method_label']})")
    ax.set_xlabel("component")
    ax.set_ylabel("singular value / sum")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def save_latents(path: str, probe_runs: list) -> None:
    """DIR/latents.npz: teacher and student latents, height and friction labels, run and agent."""
    cat = lambda key: np.concatenate([p[key] for p in probe_runs])  # noqa: E731
    d = probe_runs[0]["teacher"].shape[1] if probe_runs[0]["teacher"] is not None else \
        probe_runs[0]["student"].shape[1]
    arrays = {"height": cat("height").astype(np.float32), "friction": cat("friction").astype(np.float32),
              "run": np.concatenate([np.full(len(p["height"]), i) for i, p in enumerate(probe_runs)]).astype(np.int32),
              "agent": cat("agent").astype(np.int32), "step": cat("step").astype(np.int32)}
    for enc in ("teacher", "student"):
        # a variant without this encoder stores an empty (0, d) array
        arrays[enc] = (cat(enc).astype(np.float32) if probe_runs[0][enc] is not None
                       else np.zeros((0, d), np.float32))
    np.savez_compressed(path, **arrays)


def _plot_figures(out_dir: str, results_list: list) -> list:
    """The success, motion and spectrum figures into out_dir (success and motion only from results
    with a stairs grid, the spectrum only from those with a probe); returns the file names."""
    files = []
    full = _with_stairs(results_list)
    if full:
        plot_success(full, os.path.join(out_dir, "success_vs_riser.png"))
        plot_motion(full, os.path.join(out_dir, "motion_vs_riser.png"))
        files += ["success_vs_riser.png", "motion_vs_riser.png"]
    if any("representation" in r for r in results_list):
        plot_spectrum(results_list, os.path.join(out_dir, "singular_spectrum.png"))
        files.append("singular_spectrum.png")
    return files


def write_outputs(out_dir: str, results: dict, probe_runs: list, want_latents: bool) -> list:
    """results.json, tables.md and the PNG figures of one checkpoint; returns the file names."""
    os.makedirs(out_dir, exist_ok=True)
    paper = load_paper_results()
    write_json(os.path.join(out_dir, "results.json"), results)
    with open(os.path.join(out_dir, "tables.md"), "w") as f:
        f.write(tables_markdown([results], paper))
    files = ["results.json", "tables.md"] + _plot_figures(out_dir, [results])
    for enc in ("teacher", "student"):
        if probe_runs and probe_runs[0][enc] is not None:
            name = f"pca_{enc}.png"
            plot_pca(probe_runs[0], enc, os.path.join(out_dir, name),
                     f"{'Teacher' if enc == 'teacher' else 'Student'} encoder, {results['method_label']} (run 1)")
            files.append(name)
    if want_latents:
        save_latents(os.path.join(out_dir, "latents.npz"), probe_runs)
        files.append("latents.npz")
    return files


def distinct_labels(results_list: list) -> list:
    """Copies of the results whose method labels are unique: where checkpoints share one (same variant),
    each gets its place in the list (as the --compare subfolders), run folder and iteration appended,
    e.g. 'Ours [0: dynawm-boxes @ 816]'."""
    labels = [r["method_label"] for r in results_list]
    out = []
    for i, r in enumerate(results_list):
        r = dict(r)
        if labels.count(r["method_label"]) > 1:
            folder, name = os.path.split(os.path.abspath(r["checkpoint"]))
            # train.py writes <run>/checkpoints/{last,ckpt_NNNNNN}.pt: name the run; otherwise the file
            generic = os.path.basename(folder) == "checkpoints" and (name == "last.pt" or name.startswith("ckpt_"))
            run = os.path.basename(os.path.dirname(folder)) if generic else os.path.splitext(name)[0]
            r["method_label"] += f" [{i}: {run} @ {r['iteration']}]"
        out.append(r)
    return out


def write_compare(out_dir: str, results_list: list) -> list:
    """Combined tables (one row per method, paper reference columns) and comparison figures."""
    check_same_robot(results_list)
    results_list = distinct_labels(results_list)
    os.makedirs(out_dir, exist_ok=True)
    paper = load_paper_results()
    write_json(os.path.join(out_dir, "results.json"), {"format_version": RESULTS_FORMAT, "methods": results_list})
    with open(os.path.join(out_dir, "tables.md"), "w") as f:
        f.write(tables_markdown(results_list, paper))
    return ["results.json", "tables.md"] + _plot_figures(out_dir, results_list)


# ----------------------------------------------------------------------------------------------
# Export for deployment (§IV-D): TorchScript student encoder + actor + normalizer, and policy.json
# ----------------------------------------------------------------------------------------------
# What each observation piece is, keyed by env.obs_layout names; the scales come from the config.
_OBS_PIECES = {
    "ang_vel": ("base angular velocity in the base frame (gyro), rad/s", "ang_vel"),
    "projected_gravity": ("gravity unit vector expressed in the base frame (0, 0, -1 when upright)", None),
    "commands": ("command: forward velocity v_x (m/s), yaw rate omega_z (rad/s)", ("lin_vel_cmd", "ang_vel_cmd")),
    "leg_joint_pos": ("leg joint positions minus default_joint_pos, rad", None),
    "joint_vel": ("joint velocities of all joints (wheels included), rad/s", "joint_vel"),
    "last_actions": ("the policy's previous output after clipping to +-clip_actions (zeros at an episode start)", None),
}


def policy_spec(cfg: dict, ckpt: dict, env) -> dict:
    """Everything needed to run policy.pt elsewhere, read from the env and the checkpoint config."""
    import env as envmod
    ec = cfg["env"]
    ctl, sc = ec["control"], ec["observation"]["scales"]
    names = envmod.JOINT_NAMES
    leg, wheel = [int(i) for i in envmod.LEG], [int(i) for i in envmod.WHEEL]
    pieces, offset = [], 0
    for name, size in env.obs_layout:
        if name not in _OBS_PIECES:
            raise EvalError(f"export: evaluate.py does not know observation piece {name!r}; update _OBS_PIECES")
        desc, key = _OBS_PIECES[name]
        scale = [1.0] * size if key is None else ([float(sc[k]) for k in key] if isinstance(key, tuple)
                                                  else [float(sc[key])] * size)
        piece = {"name": name, "offset": offset, "size": size, "scale": scale, "description": desc}
        if name == "leg_joint_pos":
            piece["joints"] = [names[i] for i in leg]
            piece["subtract"] = [float(env.default_joint_pos[i]) for i in leg]
        if name in ("joint_vel",):
            piece["joints"] = list(names)
        pieces.append(piece)
        offset += size
    return {
        "format_version": 1,
        "variant": ckpt["variant"], "iteration": int(ckpt.get("iteration", -1)),
        "input": {"name": "obs_history", "shape": [-1, env.history_len, env.num_obs], "dtype": "float32",
                  "history_len": env.history_len,
                  "history_order": "oldest first: obs_history[:, -1] is the current o_t, obs_history[:, 0] the "
                                   "oldest; at an episode start every row holds the first observation",
                  "normalization": "none needed: policy.pt contains the running-mean/std observation "
                                   f"normalizer (clip +-{cfg['policy']['obs_clip']}); feed o_t exactly as below",
                  "trained_with_observation_noise": bool(ec["observation"]["noise"]["enabled"])},
        "observation": {"size": env.num_obs, "pieces": pieces,
                        "value": "each entry is scale * (raw quantity - subtract)"},
        "output": {"name": "action", "shape": [-1, env.num_actions], "dtype": "float32",
                   "clip": float(ctl["clip_actions"]),
                   "meaning": {names[i]: ("leg position target: q_target = default_joint_pos + "
                                          f"{ctl['leg_action_scale']} * clip(a) (rad)") for i in leg}
                   | {names[i]: f"wheel velocity target: qd_target = {ctl['wheel_action_scale']} * clip(a) (rad/s)"
                      for i in wheel}},
        "joint_names": list(names),
        "default_joint_pos": dict(zip(names, [float(v) for v in env.default_joint_pos])),
        "action_scale": {"leg_rad": float(ctl["leg_action_scale"]), "wheel_rad_s": float(ctl["wheel_action_scale"])},
        "pd": {"kp": dict(zip(names, [float(v) for v in env.kp0])), "kd": dict(zip(names, [float(v) for v in env.kd0])),
               "law": "tau = clip(kp * (q_target - q) + kd * (qd_target - qd), -torque_limit, torque_limit), "
                      "every physics step with targets held for the whole policy step; legs qd_target = 0, "
                      "wheels kp = 0"},
        "torque_limit": dict(zip(names, [float(v) for v in env.torque_limit])),
        "rates": {"sim_dt_s": float(env.sim_dt), "decimation": int(env.decimation), "control_dt_s": float(env.dt),
                  "control_hz": round(1.0 / env.dt, 6), "sim_hz": round(1.0 / env.sim_dt, 6)},
    }


def deployed_module(agent):
    """nn.Module obs_history (B, H, num_obs) -> action (B, 8): normalizer, student encoder, actor."""
    import torch
    from torch import nn

    class DeployedPolicy(nn.Module):
        def __init__(self, norm, encoder, actor):
            super().__init__()
            self.norm, self.encoder, self.actor = norm, encoder, actor

        def forward(self, obs_history: torch.Tensor) -> torch.Tensor:
            h = self.norm(obs_history)
            # the current o_t is the newest history row (the env's contract: last row == obs)
            return self.actor(self.encoder(h), h[:, -1])

    return DeployedPolicy(copy.deepcopy(agent.obs_norm), copy.deepcopy(agent.student_encoder),
                          copy.deepcopy(agent.actor)).cpu().float().eval()


def export_policy(path: str, out_dir: str, log=print) -> list:
    """DIR/policy.pt (TorchScript, CPU) and DIR/policy.json for the checkpoint at `path`."""
    import warnings
    import torch
    cfg, agent, ckpt = load_agent(path)
    if agent.student_encoder is None:
        raise EvalError(f"method {agent.method!r} has no student encoder: its policy needs privileged input "
                        "and cannot be deployed")
    c = copy.deepcopy(cfg["env"])
    c["terrain"]["mode"] = "flat"  # only the layouts and actuation are read; flat builds fastest
    env = make_env(c, 1, 0, ckpt)
    spec = policy_spec(cfg, ckpt, env)
    module = deployed_module(agent)
    example = torch.zeros(1, env.history_len, env.num_obs)
    os.makedirs(out_dir, exist_ok=True)
    with warnings.catch_warnings():
        # torch 2.x marks TorchScript deprecated; it is still what libtorch/C++ deployments load
        warnings.simplefilter("ignore", DeprecationWarning)
        with torch.no_grad():
            traced = torch.jit.trace(module, example)
        traced.save(os.path.join(out_dir, "policy.pt"))
    with open(os.path.join(out_dir, "policy.json"), "w") as f:
        json.dump(spec, f, indent=1)
    log(f"exported {out_dir}/policy.pt and policy.json ({spec['variant']}, input (B, {env.history_len}, "
        f"{env.num_obs}) -> action (B, {env.num_actions}))")
    return ["policy.pt", "policy.json"]


# ----------------------------------------------------------------------------------------------
# Seeing it: offscreen video (mujoco.Renderer) and the interactive viewer
# ----------------------------------------------------------------------------------------------
VIDEO_LANES = [_lane(0.32, 0.16, 10), _lane(0.26, 0.20, 10), _lane(0.30, 0.20, 13)]
_GL_HELP = ("no OpenGL backend for offscreen rendering (MUJOCO_GL={gl}: {err}). Install Mesa's EGL "
            "(Debian/Ubuntu: apt-get install libegl1 libgl1-mesa-dri) and run with MUJOCO_GL=egl, or OSMesa "
            "(apt-get install libosmesa6) with MUJOCO_GL=osmesa")


def _write_frames(path: str, frames: list, fps: float, log=print) -> str:
    """mp4 through the ffmpeg binary when there is one, else an animated GIF beside `path`."""
    import shutil
    import subprocess
    from PIL import Image
    ffmpeg = shutil.which("ffmpeg")
    if path.lower().endswith(".mp4") and ffmpeg:
        h, w, _ = frames[0].shape
        cmd = [ffmpeg, "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{w}x{h}",
               "-r", str(fps), "-i", "-", "-pix_fmt", "yuv420p", "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2", path]
        subprocess.run(cmd, input=b"".join(f.tobytes() for f in frames), check=True)
        return path
    gif = os.path.splitext(path)[0] + ".gif"
    if path.lower().endswith(".mp4"):
        log(f"ffmpeg not found: writing {gif} instead of an mp4 (install ffmpeg, e.g. apt-get install ffmpeg, "
            "for mp4)")
    images = [Image.fromarray(f).quantize(colors=128) for f in frames]
    images[0].save(gif, save_all=True, append_images=images[1:], duration=int(round(1000 / fps)), loop=0)
    return gif


def _render_model(env):
    """A model for drawing only: a copy of the simulated one (the stairs lanes are boxes on a plane,
    cheap to draw even with software GL), with a brighter headlight."""
    import copy
    m = copy.deepcopy(env.model)
    m.vis.headlight.ambient[:] = 0.35
    m.vis.headlight.diffuse[:] = 0.6
    return m


def render_video(path: str, ckpt_path: str, policy=None, seed: int = 0, max_time_s: float = 30.0,
                 width: int = 400, height: int = 300, overrides=(), log=print) -> str:
    """Render one robot on each of VIDEO_LANES side by side, offscreen; returns the file written."""
    os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is first imported
    try:
        import mujoco  # imports the MUJOCO_GL backend: a missing GL library fails here
    except (ImportError, AttributeError, OSError, RuntimeError) as e:
        raise EvalError(_GL_HELP.format(gl=os.environ.get("MUJOCO_GL"), err=f"{type(e).__name__}: {e}")) from None
    cfg, agent, ckpt = load_agent(ckpt_path)
    policy = choose_policy(agent, policy)
    frames, renderers, datas, cams = [], [], [], []
    fps_every = 4  # 12.5 frames/s at the 50 Hz policy: software GL renders ~0.1 s a frame

    def on_step(env):
        if not renderers:
            model = _render_model(env)
            try:
                renderers.append(mujoco.Renderer(model, height, width))
            except Exception as e:  # noqa: BLE001 - every GL failure means the same to the user
                raise EvalError(_GL_HELP.format(gl=os.environ.get("MUJOCO_GL"), err=str(e).splitlines()[0])) \
                    from None
            for i in range(env.num_envs):
                datas.append(mujoco.MjData(model))
                cam = mujoco.MjvCamera()
                cam.distance, cam.azimuth, cam.elevation = 3.0, 60.0, -15.0  # from the side, ahead
                cams.append(cam)
        on_step.count = getattr(on_step, "count", 0) + 1
        if on_step.count % fps_every:
            return
        model = renderers[0].model
        row = []
        for i, (d, cam) in enumerate(zip(datas, cams)):
            state = env.batch.get_data(i)
            d.qpos[:], d.qvel[:] = state.qpos, state.qvel
            mujoco.mj_kinematics(model, d)
            cam.lookat[:] = d.qpos[:3]
            renderers[0].update_scene(d, camera=cam)
            row.append(renderers[0].render())
        frames.append(np.concatenate(row, axis=1))

    run_stairs(agent, policy, ckpt, cfg["env"], VIDEO_LANES, 1, PROTOCOL["command_vx_m_s"], seed,
               overrides=overrides, max_time_s=max_time_s, on_step=on_step)
    if not frames:
        raise EvalError("no frames rendered: every robot's episode ended in its first step")
    dt = cfg["env"]["sim"]["dt"] * cfg["env"]["sim"]["decimation"]
    out = _write_frames(path, frames, 1.0 / (fps_every * dt), log)
    log(f"wrote {out}: {len(frames)} frames, lanes " + ", ".join(
        f"{100 * ln['tread']:.0f}x{100 * ln['riser']:.0f} cm x{ln['num_steps']}" for ln in VIDEO_LANES))
    return out


def view(ckpt_path: str, policy=None, seed: int = 0, overrides=()) -> None:
    """Interactive mujoco.viewer on one robot climbing the 32 x 16 cm lane, in real time, episode
    after episode until the window is closed."""
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        # checked here because GLFW's failure inside the viewer exits the process
        raise EvalError("--view needs a display (DISPLAY is not set); use --video FILE.mp4 to render offscreen")
    import mujoco
    import mujoco.viewer
    cfg, agent, ckpt = load_agent(ckpt_path)
    policy = choose_policy(agent, policy)
    c = scene_env_cfg(cfg["env"], [VIDEO_LANES[0]], PROTOCOL["command_vx_m_s"], 60.0, overrides=overrides)
    env = make_env(c, 1, seed, ckpt)
    act = make_actor(agent, policy)
    obs = env.reset()
    d = mujoco.MjData(env.model)
    env.batch.get_data(0, d)
    mujoco.mj_forward(env.model, d)
    try:
        handle = mujoco.viewer.launch_passive(env.model, d)
    except Exception as e:  # noqa: BLE001 - no display, no GLFW: one message
        raise EvalError(f"--view needs a display and GLFW ({type(e).__name__}: {e}); use --video offscreen") from None
    with handle as viewer:
        while viewer.is_running():
            t0 = time.time()
            obs, _, _, _ = env.step(act(obs))
            env.batch.get_data(0, d)
            mujoco.mj_forward(env.model, d)
            viewer.sync()
            time.sleep(max(0.0, env.dt - (time.time() - t0)))


# ----------------------------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------------------------
def _default_out(ckpt_path: str) -> str:
    stem = os.path.splitext(os.path.basename(ckpt_path))[0]
    return os.path.join(os.path.dirname(os.path.abspath(ckpt_path)), f"eval-{stem}")


def _read_results(path: str) -> dict:
    try:
        with open(path) as f:
            res = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise EvalError(f"cannot read results file {path}: {e}") from None
    if not isinstance(res, dict) or res.get("format_version") != RESULTS_FORMAT or "robot" not in res:
        raise EvalError(f"{path} is not a results.json of evaluate.py")
    return res


def _robot_of(path: str) -> dict:
    """{'checkpoint', 'robot'} of a checkpoint or results.json, for the --compare check."""
    if path.endswith(".json"):
        res = _read_results(path)
        return {"checkpoint": res["checkpoint"], "robot": res["robot"]}
    import dynawm
    try:
        ckpt = dynawm.read_checkpoint(path)
        return {"checkpoint": os.path.abspath(path), "robot": robot_signature(ckpt)}
    except (FileNotFoundError, ValueError) as e:
        raise EvalError(str(e)) from None
    except (KeyError, TypeError) as e:
        raise EvalError(f"{path} is not a complete DynaWM checkpoint ({type(e).__name__}: {e})") from None


def _results_for(path: str, out_dir: str, a, log) -> dict:
    """Evaluate a checkpoint into out_dir, or read a results.json written earlier."""
    if path.endswith(".json"):
        return _read_results(path)
    res, probes = evaluate_checkpoint(path, a.runs, a.agents, a.policy, a.seed, a.noise, a.randomize, a.set,
                                      a.max_time_s, log, risers=a.risers, probe_only=a.probe_only,
                                      flat_only=a.flat_only)
    files = write_outputs(out_dir, res, probes, a.save_latents)
    log(f"wrote {out_dir}/: " + ", ".join(files))
    return res


def reference_hop_report(a, log) -> dict:
    """--reference-hop: run_reference_hop for the checkpoint, a table on stdout, reference_hop.json in --out."""
    cfg, agent, ckpt = load_agent(a.checkpoint)
    risers = a.risers or [0.12]
    agents = a.agents_given or 16
    res = run_reference_hop(agent, ckpt, cfg["env"], risers, agents, a.seed, noise=a.noise, overrides=a.set,
                            mixes=a.hop_mix)
    rows = []
    for beta, (i, h) in itertools.product(a.hop_mix, enumerate(risers)):
        sel = (res["lane"] == i) & (res["mix"] == beta)
        t = res["treads"][sel]
        f = sel & res["fell"]
        rows.append({"hop_mix": beta, "riser_m": h, "robots": int(sel.sum()), "mean_treads": float(t.mean()),
                     "reached_first": float(np.mean(t >= 1)), "reached_top": float(np.mean(t == res["num_steps"])),
                     "fell": float(np.mean(res["fell"][sel])),
                     # of the robots that fell: nose-down (projected gravity x > 0.5) and speed, before the fall
                     "fell_nose_down": float(np.mean(res["fall_gx"][f] > 0.5)) if f.any() else None,
                     "fall_vx_m_s": float(np.mean(res["fall_vx"][f])) if f.any() else None})
    print(f"reference hop (zones {res['zones']} m, knee {res['knee']} rad, hip lean {res['lean']} rad) over the "
          f"teacher of {a.checkpoint}; {res['tread']} m treads, {res['num_steps']} steps, v_x {res['command_vx']} m/s, "
          f"noise {'on' if a.noise else 'off'}")
    print("| β_mix | riser (m) | robots | treads reached (mean) | reached the first | reached the top | fell | "
          "of those, nose-down | their speed (m/s) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        down = "–" if r["fell_nose_down"] is None else f"{100 * r['fell_nose_down']:.0f} %"
        vx = "–" if r["fall_vx_m_s"] is None else f"{r['fall_vx_m_s']:.2f}"
        print(f"| {r['hop_mix']:g} | {r['riser_m']:.2f} | {r['robots']} | {r['mean_treads']:.2f} | "
              f"{100 * r['reached_first']:.0f} % | {100 * r['reached_top']:.0f} % | {100 * r['fell']:.0f} % | "
              f"{down} | {vx} |")
    out = a.out or _default_out(a.checkpoint)
    os.makedirs(out, exist_ok=True)
    write_json(os.path.join(out, "reference_hop.json"), {"rows": rows, "zones": res["zones"], "knee": res["knee"],
                                                         "lean": res["lean"], "noise": bool(a.noise)})
    log(f"wrote {out}/reference_hop.json")
    return {"rows": rows}


def _riser_list(text: str) -> list:
    """argparse type of --risers: comma-separated positive heights in metres."""
    try:
        risers = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--risers takes comma-separated metres, e.g. 0.04,0.08, got '{text}'")
    if not risers or min(risers) <= 0 or max(risers) > 0.4:
        raise argparse.ArgumentTypeError(f"--risers: heights must lie in (0, 0.4] m, got '{text}'")
    return risers


def _mix_list(text: str) -> list:
    """argparse type of --hop-mix: comma-separated, distinct action mix weights in [0, 1]."""
    try:
        mixes = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--hop-mix takes comma-separated weights, e.g. 0,0.5,1, got '{text}'")
    if min(mixes) < 0 or max(mixes) > 1 or len(set(mixes)) < len(mixes):
        raise argparse.ArgumentTypeError(f"--hop-mix: distinct weights in [0, 1], got '{text}'")
    return mixes


def main(argv=None) -> int:
    """CLI entry point; returns the exit status."""
    p = argparse.ArgumentParser(
        description="Evaluate a DynaWM checkpoint with the paper's protocol (Tables I, II, V, PCA and motion "
                    "figures), export the deployed policy, or watch it. --export, --video and --view each do "
                    "only that; without them the evaluation runs.")
    p.add_argument("checkpoint", nargs="?", help="checkpoint written by train.py")
    p.add_argument("--out", help="output folder (default: eval-<checkpoint name> beside the checkpoint)")
    p.add_argument("--runs", type=int, help="independent evaluation runs (paper: 5)")
    p.add_argument("--agents", type=int, help="robots per stair configuration and per probe (paper: 150)")
    p.add_argument("--quick", action="store_true",
                   help="smoke test: 1 run, 2 agents, episodes capped at 4 s (not the paper protocol)")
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
    p.add_argument("--noise", action="store_true", help="observation noise on (default off)")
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
    p.add_argument("--hop-mix", type=_mix_list, metavar="B[,B...]",
                   help="with --reference-hop: the action mix weights β_mix in [0, 1] to play, one group of robots "
                        "each (1 = the reference alone in its zones, the default; 0 = the teacher alone)")
    a = p.parse_args(argv)
    if a.runs is not None and a.runs < 1 or a.agents is not None and a.agents < 1:
        p.error("--runs and --agents must be >= 1")
    for flag, given in (("--probe-only", a.probe_only), ("--flat-only", a.flat_only)):
        if given and a.risers:
            p.error(f"--risers sets Table II's stairs grid, which {flag} does not run")
    if a.probe_only and a.flat_only:
        p.error("--probe-only and --flat-only exclude each other")
    if a.flat_only and a.save_latents:
        p.error("--save-latents stores the probe's latents, which --flat-only does not run")
    a.max_time_s = 4.0 if a.quick else None
    a.runs = a.runs or (1 if a.quick else 5)
    if a.hop_mix is not None and not a.reference_hop:
        p.error("--hop-mix goes with --reference-hop")
    a.hop_mix = a.hop_mix or [1.0]
    if a.reference_hop and (a.policy == "student" or a.probe_only or a.flat_only or a.compare):
        p.error("--reference-hop plays over the teacher alone; it takes no --policy student, --probe-only, "
                "--flat-only or --compare")
    a.agents_given = a.agents
    a.agents = a.agents or (2 if a.quick else 150)
    if a.video:
        os.environ.setdefault("MUJOCO_GL", "egl")  # must precede the first mujoco import
    log = lambda msg: print(msg, file=sys.stderr, flush=True)  # noqa: E731
    import torch
    # batch-1..2000 MLPs gain nothing from intra-op threads, and their spin-waits fight the physics
    # threads for the cores (measured: 2.7 ms per tiny matmul on a busy 2-core machine)
    torch.set_num_threads(1)
    try:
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
        if a.reference_hop:
            reference_hop_report(a, log)
            actions = True
        if a.export:
            export_policy(a.checkpoint, a.export, log)
            actions = True
        if a.video:
            render_video(a.video, a.checkpoint, a.policy, a.seed, overrides=a.set, log=log)
            actions = True
        if a.view:
            view(a.checkpoint, a.policy, a.seed, a.set)
            actions = True
        if not actions:
            _results_for(a.checkpoint, a.out or _default_out(a.checkpoint), a, log)
        return 0
    except EvalError as e:
        print(f"evaluate.py: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("evaluate.py: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
