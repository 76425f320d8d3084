"""Evaluation of DynaWM checkpoints: the paper's protocol, tables, figures and a deployable export.

The first part of this file is a small numpy-only metric library (PCA, PC-Corr, linear probe,
CCA, effective rank, motion-quality metrics, success detection). train.py imports
`pc_correlation` and `effective_rank` during training, so importing this module stays cheap:
torch, mujoco, env.py and matplotlib are imported only inside the functions that need them.
"""
from __future__ import annotations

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


def e_smooth(q, mask) -> np.ndarray:
    """E_smooth: mean over steps of sum_j (q_t - 2 q_{t-1} + q_{t-2})^2 (joint second difference,
    rad^2 per policy step, as in HoST's evaluation). A step counts only when it and its two
    predecessors are all in the mask, so no difference straddles a reset."""
    q = np.asarray(q, dtype=np.float64)
    mask = np.asarray(mask, dtype=bool)
    d2 = ((q[2:] - 2.0 * q[1:-1] + q[:-2]) ** 2).sum(axis=-1)
    m = mask[2:] & mask[1:-1] & mask[:-2]
    return _masked_mean(d2, m)


def e_energy(torques, joint_vel, mask) -> np.ndarray:
    """E_engy: mean over steps of sum_j |tau_j * qdot_j| (mechanical joint power, W)."""
    p = np.abs(np.asarray(torques, dtype=np.float64) * np.asarray(joint_vel, dtype=np.float64))
    return _masked_mean(p.sum(axis=-1), mask)


def e_acc(base_lin_acc, mask) -> np.ndarray:
    """E_acc: mean over steps of ||a_base|| (base linear acceleration, gravity removed, m/s^2)."""
    a = np.linalg.norm(np.asarray(base_lin_acc, dtype=np.float64), axis=-1)
    return _masked_mean(a, mask)


# ----------------------------------------------------------------------------------------------
# Success detection on stair lanes
# ----------------------------------------------------------------------------------------------

OUTCOME_RUNNING, OUTCOME_SUCCESS, OUTCOME_FELL, OUTCOME_STALLED = 0, 1, 2, 3
OUTCOME_NAMES = {OUTCOME_RUNNING: "running", OUTCOME_SUCCESS: "success",
                 OUTCOME_FELL: "fell", OUTCOME_STALLED: "stalled"}


class SuccessDetector:
    """Tracks the first episode of each robot on a stair lane.

    Success: the base x passes `goal_x` (on the top landing) before any termination and within
    `time_limit_steps`. A termination (done that is not a time-out) first is a fall; reaching
    the time limit (or an env time-out) first is a stall. Once decided, an outcome never changes,
    so the env's automatic resets cannot turn a failure into a success.
    """

    def __init__(self, goal_x, time_limit_steps: int):
        self.goal_x = np.asarray(goal_x, dtype=np.float64).ravel()
        self.time_limit_steps = int(time_limit_steps)
        n = self.goal_x.shape[0]
        self.outcome = np.full(n, OUTCOME_RUNNING, dtype=np.int64)
        self.decided_step = np.full(n, -1, dtype=np.int64)
        self.steps = 0

    def update(self, base_x_before_reset, done, time_outs) -> None:
        """Feed one policy step: base x at the end of the step (before any reset of a robot that
        is done), the env's done and time_outs flags."""
        x = np.asarray(base_x_before_reset, dtype=np.float64).ravel()
        done = np.asarray(done, dtype=bool).ravel()
        time_outs = np.asarray(time_outs, dtype=bool).ravel()
        self.steps += 1
        open_ = self.outcome == OUTCOME_RUNNING
        # Order matters within a step: crossing the goal wins over a fall in the same step only
        # if the robot was not terminated, since a terminated base may have been thrown forward.
        fell = open_ & done & ~time_outs
        success = open_ & ~fell & (x >= self.goal_x)
        stalled = open_ & ~fell & ~success & (time_outs | (self.steps >= self.time_limit_steps))
        for mask, code in ((fell, OUTCOME_FELL), (success, OUTCOME_SUCCESS),
                           (stalled, OUTCOME_STALLED)):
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


def detect_success(base_x, done, time_outs, goal_x, time_limit_steps: int) -> np.ndarray:
    """Outcome codes (N,) for time-major (T, N) trajectories; see SuccessDetector."""
    base_x = np.asarray(base_x, dtype=np.float64)
    det = SuccessDetector(goal_x, time_limit_steps)
    for t in range(base_x.shape[0]):
        det.update(base_x[t], np.asarray(done)[t], np.asarray(time_outs)[t])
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
