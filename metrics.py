"""Numpy-only metrics: PCA (§II-B); PC-Corr, probe R², CCA (§IV-B, Table I); stair success (Table II); E_smooth, E_acc, E_engy (Table V)."""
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


class RecoveryDetector:
    """Tracks the stand-up trial of each robot (recovery.py): success once it has been upright for `hold_steps`
    consecutive policy steps, the last of them within `limit_steps` of the start; failure at the limit, or where
    its episode ends first (an unstable simulation). Once decided, an outcome never changes."""

    def __init__(self, n: int, hold_steps: int, limit_steps: int):
        self.hold_steps, self.limit_steps = max(1, int(hold_steps)), int(limit_steps)
        self.success = np.zeros(n, bool)
        self.decided = np.zeros(n, bool)
        self.upright_from = np.full(n, -1, np.int64)    # the step its held upright pose began (successes)
        self._streak = np.zeros(n, np.int64)
        self.steps = 0

    def update(self, upright, done) -> None:
        """Feed one policy step: (N,) bool upright at its end, and the env's done."""
        upright = np.asarray(upright, bool).ravel()
        done = np.asarray(done, bool).ravel()
        self.steps += 1
        open_ = ~self.decided
        self._streak = np.where(open_ & upright & ~done, self._streak + 1, 0)
        ok = open_ & (self._streak >= self.hold_steps)
        self.success[ok] = True
        self.upright_from[ok] = self.steps - self.hold_steps
        self.decided |= ok | (open_ & (done | (self.steps >= self.limit_steps)))

    @property
    def finished(self) -> bool:
        """True once every robot has an outcome."""
        return bool(self.decided.all())

    @property
    def active(self) -> np.ndarray:
        """(N,) bool: robots still in their undecided trial."""
        return ~self.decided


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
