"""metrics.py against synthetic data with known answers, and the one-way, cheap imports of the evaluation."""
import os
import subprocess
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import metrics  # noqa: E402


def _noisy_linear(n=4000, d=16, noise=0.5, seed=0):
    """Latent = label * direction + isotropic noise; returns latents, labels, expected corr."""
    rng = np.random.default_rng(seed)
    y = rng.uniform(0.0, 0.2, n)
    y_std = y.std()
    direction = rng.normal(size=d)
    direction /= np.linalg.norm(direction)
    scale = 10.0  # signal std = scale * std(y)
    x = scale * np.outer(y, direction) + noise * rng.normal(size=(n, d))
    sig_var = (scale * y_std) ** 2
    return x, y, sig_var, noise ** 2


def test_pca_recovers_known_axes():
    rng = np.random.default_rng(1)
    n = 5000
    # Known axes with stds 3, 1, 0.1 in a rotated frame.
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    z = rng.normal(size=(n, 3)) * np.array([3.0, 1.0, 0.1])
    x = z @ q.T + np.array([5.0, -2.0, 1.0])
    scores, comps, var = metrics.pca(x)
    assert np.allclose(var, [9.0, 1.0, 0.01], rtol=0.08)
    assert abs(abs(comps[0] @ q[:, 0]) - 1.0) < 1e-3
    assert abs(abs(comps[1] @ q[:, 1]) - 1.0) < 1e-2
    assert np.allclose(comps @ comps.T, np.eye(3), atol=1e-10)
    assert np.allclose(scores.mean(axis=0), 0.0, atol=1e-9)


def test_pc_correlation_noisy_linear_known_value():
    x, y, sig_var, noise_var = _noisy_linear()
    # PC1 aligns with the signal direction; its score is signal + noise projected on 1 axis,
    # so r = sqrt(sig / (sig + noise_var)).
    expected = np.sqrt(sig_var / (sig_var + noise_var))
    got = metrics.pc_correlation(x, y)
    assert abs(got - expected) < 0.02, (got, expected)
    assert metrics.pc_correlation(x, -y) == pytest.approx(got)  # absolute value


def test_pc_correlation_misses_label_off_the_main_axis():
    # Label lives on a low-variance axis: a probe finds it, PC1 does not.
    rng = np.random.default_rng(2)
    n = 4000
    y = rng.normal(size=n)
    x = np.column_stack([10.0 * rng.normal(size=n), y + 0.1 * rng.normal(size=n)])
    assert metrics.pc_correlation(x, y) < 0.1
    assert metrics.linear_probe_r2(x, y) > 0.95


def test_pc_correlation_degenerate_inputs():
    x = np.ones((100, 4))
    assert metrics.pc_correlation(x, np.arange(100.0)) == 0.0
    assert np.isnan(metrics.pc_correlation(np.random.default_rng(0).normal(size=(100, 4)), np.zeros(100)))
    with pytest.raises(ValueError):
        metrics.pc_correlation(np.zeros((10, 2)), np.zeros(9))


def test_linear_probe_r2_known_value():
    rng = np.random.default_rng(3)
    n, d = 6000, 8
    y = rng.normal(size=n)
    w = rng.normal(size=d)
    # y = latent @ w' + noise with noise variance chosen for R^2 = 0.8
    x = rng.normal(size=(n, d))
    signal = x @ w
    noise_std = np.sqrt(signal.var() * (1 / 0.8 - 1))
    y = signal + noise_std * rng.normal(size=n)
    r2 = metrics.linear_probe_r2(x, y)
    assert abs(r2 - 0.8) < 0.02, r2
    # Pure noise latents: held-out R^2 is about 0 (slightly negative), never high.
    r2_noise = metrics.linear_probe_r2(rng.normal(size=(n, d)), y)
    assert -0.02 < r2_noise < 0.02


def test_linear_probe_group_split_keeps_groups_apart():
    # Each group has its own random offset in y that the latent also carries: a random split
    # lets the probe memorize it, a group split cannot.
    rng = np.random.default_rng(4)
    groups = np.repeat(np.arange(40), 50)
    group_code = rng.normal(size=(40, 50))  # d > groups: a linear map can memorize them
    x = group_code[groups] + 0.01 * rng.normal(size=(2000, 50))
    y = rng.normal(size=40)[groups]
    assert metrics.linear_probe_r2(x, y) > 0.95
    assert metrics.linear_probe_r2(x, y, groups=groups) < 0.5
    tr, te = metrics._split_indices(2000, 0.7, 0, groups)
    assert not set(groups[tr]) & set(groups[te])


def test_cca_shared_dimensions():
    rng = np.random.default_rng(5)
    n, k = 5000, 3
    shared = rng.normal(size=(n, k))
    a = np.column_stack([shared, rng.normal(size=(n, 5))]) @ rng.normal(size=(8, 8))
    b = np.column_stack([shared, rng.normal(size=(n, 4))]) @ rng.normal(size=(7, 7))
    rho = metrics.cca(a, b)
    assert rho.shape == (7,)
    assert np.all(np.diff(rho) <= 1e-12)
    assert np.all(rho[:k] > 0.999)
    assert np.all(rho[k:] < 0.1)  # independent parts: ~sqrt(d/n)
    assert metrics.cca(a, a)[:8].min() > 0.999


def test_cca_counts_collapsed_dimensions_as_zero():
    rng = np.random.default_rng(6)
    n = 3000
    teacher = rng.normal(size=(n, 8))
    # Student collapsed onto 2 directions (rank 2 in 8 dims).
    student = teacher[:, :2] @ rng.normal(size=(2, 8))
    rho = metrics.cca(student, teacher)
    assert rho.shape == (8,)
    assert rho[:2].min() > 0.999
    assert np.all(rho[2:] == 0.0)
    assert rho.mean() == pytest.approx(0.25, abs=1e-3)


def test_effective_rank_known_values():
    rng = np.random.default_rng(7)
    n, d = 4000, 32
    for k in (1, 4, 10):
        # Equal singular values on k orthonormal directions: effective rank exactly k.
        q, _ = np.linalg.qr(rng.normal(size=(d, k)))
        u, _ = np.linalg.qr(rng.normal(size=(n, k)))
        u -= u.mean(axis=0)
        u, _ = np.linalg.qr(u)  # orthonormal and centered columns
        x = u @ q.T + 3.0  # offset: centering must remove it
        assert metrics.effective_rank(x) == pytest.approx(k, rel=1e-6)
        sv = metrics.singular_values(x)
        assert np.sum(sv > 1e-8 * sv[0]) == k
    # Random rank-k data: spectrum not flat, so slightly below k but above k - 1.
    x = rng.normal(size=(n, 5)) @ rng.normal(size=(5, d))
    assert 4.0 < metrics.effective_rank(x) <= 5.0 + 1e-9
    assert metrics.effective_rank(np.zeros((10, 4))) == 0.0


def test_motion_metrics_known_values():
    t = np.arange(50) * 0.02
    # q = c t^2 on two joints: second difference is 2 c dt^2 at every step.
    c, dt = 3.0, 0.02
    q = np.stack([c * t ** 2, -c * t ** 2], axis=-1)[:, None, :]  # (T, 1, 2)
    mask = np.ones((50, 1), bool)
    assert metrics.e_smooth(q, mask)[0] == pytest.approx(2 * (2 * c * dt ** 2) ** 2)
    # A reset jump inside a masked-out step must not count.
    q2 = q.copy()
    q2[25:] += 1.0
    m2 = mask.copy()
    m2[25] = False
    assert metrics.e_smooth(q2, m2)[0] == pytest.approx(2 * (2 * c * dt ** 2) ** 2)
    assert metrics.e_smooth(q2, mask)[0] > 0.01
    tau = np.full((50, 1, 2), 2.0)
    qd = np.full((50, 1, 2), -1.5)
    assert metrics.e_energy(tau, qd, mask)[0] == pytest.approx(6.0)
    acc = np.zeros((50, 1, 3))
    acc[..., 0], acc[..., 2] = 3.0, 4.0
    assert metrics.e_acc(acc, mask)[0] == pytest.approx(5.0)
    assert np.isnan(metrics.e_acc(acc, np.zeros_like(mask))[0])


def _scripted(kind, steps=200, goal=6.0):
    """One robot's trajectory: base x, done, time_outs."""
    x = np.zeros(steps)
    done = np.zeros(steps, bool)
    tout = np.zeros(steps, bool)
    if kind == "success":
        x[:] = np.linspace(0.0, 8.0, steps)
    elif kind == "fall":
        x[:] = np.linspace(0.0, 8.0, steps)
        done[100] = True  # terminated at x = 4 m; the fresh episode then restarts at 0
        x[101:] = np.linspace(0.0, 8.0, steps)[:steps - 101] * 3.0  # would cross 6 m later
    elif kind == "stall":
        x[:] = np.minimum(np.linspace(0.0, 8.0, steps), 5.0)  # stuck below the landing
    elif kind == "fall_thrown_forward":
        x[:] = np.linspace(0.0, 5.0, steps)
        x[50] = 7.0  # terminated in the same step in which the base flies past the goal
        done[50] = True
    return x, done, tout


def test_success_detector_scripted_trajectories():
    kinds = ["success", "fall", "stall", "fall_thrown_forward"]
    trajs = [_scripted(k) for k in kinds]
    x = np.stack([t[0] for t in trajs], axis=1)
    done = np.stack([t[1] for t in trajs], axis=1)
    tout = np.stack([t[2] for t in trajs], axis=1)
    out = metrics.detect_success(x, done, tout, goal_x=np.full(4, 6.0), time_limit_steps=200)
    assert list(out) == [metrics.OUTCOME_SUCCESS, metrics.OUTCOME_FELL, metrics.OUTCOME_STALLED, metrics.OUTCOME_FELL]


def test_success_detector_time_limit_and_env_timeout():
    x = np.stack([np.linspace(0, 8, 100)] * 2, axis=1)
    done = np.zeros((100, 2), bool)
    tout = np.zeros((100, 2), bool)
    done[10, 1] = tout[10, 1] = True  # env time-out before reaching the goal: a stall
    # Goal reached at step ~75, after a time limit of 50 steps: a stall.
    out = metrics.detect_success(x, done, tout, goal_x=np.full(2, 6.0), time_limit_steps=50)
    assert list(out) == [metrics.OUTCOME_STALLED, metrics.OUTCOME_STALLED]
    det = metrics.SuccessDetector(np.full(2, 6.0), 100)
    assert not det.finished and det.active.all()


def test_mean_std():
    r = metrics.mean_std([1.0, 2.0, 3.0, np.nan])
    assert r == {"mean": 2.0, "std": 1.0, "n": 3}
    assert metrics.mean_std([0.5])["std"] is None


def test_import_is_cheap():
    # no torch/mujoco/matplotlib at import time (train.py imports metrics).
    # Imports run one way, evaluate -> report -> metrics: a module loads none of those above it.
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    for module, above in (("metrics", ("report", "evaluate")), ("report", ("evaluate",)), ("evaluate", ())):
        code = (f"import sys; import {module}; "
                f"bad = [m for m in ('torch', 'mujoco', 'matplotlib', 'env') + {above!r} if m in sys.modules]; "
                "assert not bad, bad")
        subprocess.run([sys.executable, "-c", code], cwd=root, check=True)


def test_motion_accumulator_matches_array_functions():
    rng = np.random.default_rng(8)
    T, N, J = 60, 5, 8
    q = np.cumsum(rng.normal(size=(T, N, J)), axis=0)
    tau, qd, acc = rng.normal(size=(T, N, J)), rng.normal(size=(T, N, J)), rng.normal(size=(T, N, 3))
    mask = rng.uniform(size=(T, N)) > 0.2
    mask[:, 4] = False  # a robot with no counted step
    acc_ = metrics.MotionAccumulator(N)
    for t in range(T):
        acc_.update(q[t], tau[t], qd[t], acc[t], mask[t])
    r = acc_.result()
    np.testing.assert_allclose(r["e_smooth"], metrics.e_smooth(q, mask), rtol=1e-12)
    np.testing.assert_allclose(r["e_engy"], metrics.e_energy(tau, qd, mask), rtol=1e-12)
    np.testing.assert_allclose(r["e_acc"], metrics.e_acc(acc, mask), rtol=1e-12)
    assert np.isnan(r["e_smooth"][4])


def test_success_detector_left_lane_and_per_robot_limits():
    x = np.stack([np.linspace(0, 8, 100)] * 3, axis=1)
    zeros = np.zeros((100, 3), bool)
    off = zeros.copy()
    off[30:, 0] = True  # robot 0 drifts into the neighbouring lane before the goal
    # robot 1 reaches x = 6 at step ~75: success with a limit of 90 steps, a stall with 60
    out = metrics.detect_success(x, zeros, zeros, np.full(3, 6.0), np.array([90, 90, 60]), off)
    assert list(out) == [metrics.OUTCOME_LEFT_LANE, metrics.OUTCOME_SUCCESS, metrics.OUTCOME_STALLED]
