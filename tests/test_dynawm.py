"""Unit tests of networks.py, dynawm.py (with stair_aids.py's action mix) and checkpoint.py against numbers worked
out by hand (no MuJoCo simulation needed: a fake env)."""
import glob
import math
import os
import sys
import warnings

import numpy as np
import pytest
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import checkpoint as C  # noqa: E402
import config as CFG  # noqa: E402
import dynawm as D  # noqa: E402
import networks as N  # noqa: E402
import stair_aids as SA  # noqa: E402
from config import load_config  # noqa: E402
from networks import RunningNorm, WorldModel, DenseLNSwishBlock, PlainResBlock  # noqa: E402

torch.set_num_threads(1)
NUM_OBS, NUM_PRIV, H, A = 6, 10, 3, 4
SMALL = ["policy.teacher_encoder=[16]", "policy.student_encoder=[16]", "policy.actor=[16]", "policy.critic=[16]",
         "policy.world_model.width=16", "policy.predictor=[8]", "policy.latent_dim=8", "algorithm.num_steps=4",
         "algorithm.num_epochs=2", "algorithm.num_minibatches=2", "algorithm.student_epochs=2",
         "algorithm.student_minibatches=2"]


# each method with the keys it requires (cts, rma and robust: no world model, no momentum target)
METHODS_OFF = {"dynawm": (), **{m: (f"algorithm.method={m}", "algorithm.world_model='off'",
                                    "algorithm.momentum_target=false") for m in ("cts", "rma", "robust")}}


def config(*overrides):
    return load_config(None, [*SMALL, *overrides])


def make(num_envs=8, *overrides):
    torch.manual_seed(0)
    cfg = config(*overrides)
    agent = D.Agent(cfg, NUM_OBS, NUM_PRIV, H, A)
    return cfg, agent, D.DynaWM(agent, cfg, num_envs, "cpu")


class FakeEnv:
    """Deterministic stand-in with the contract's env API: robot 1 times out at step 1, robot 2 falls at step 2."""

    def __init__(self, num_envs=8):
        self.num_envs, self.num_obs, self.num_privileged, self.history_len, self.num_actions = num_envs, NUM_OBS, \
            NUM_PRIV, H, A
        self.rng, self.t = np.random.default_rng(0), 0
        self.terrain_label = np.linspace(0, 0.2, num_envs).astype(np.float32)
        self.final = None

    def _obs(self):
        priv = self.rng.normal(size=(self.num_envs, NUM_PRIV)).astype(np.float32)
        return {"obs": priv[:, :NUM_OBS].copy(), "privileged": priv,
                "obs_history": self.rng.normal(size=(self.num_envs, H, NUM_OBS)).astype(np.float32)}

    def reset(self):
        return self._obs()

    def hop_ref_actions(self):
        # a reference for robot 3's (a teacher's) first action only; NaN (none) elsewhere
        ref = np.full((self.num_envs, A), np.nan)
        ref[3, 0] = 2.0
        return ref

    def step(self, actions):
        assert actions.shape == (self.num_envs, A) and actions.dtype == np.float32
        done = np.zeros(self.num_envs, bool)
        timeout = np.zeros(self.num_envs, bool)
        if self.t == 1:
            done[1] = timeout[1] = True
        unstable = np.zeros(self.num_envs, bool)
        if self.t == 2:
            done[2] = unstable[2] = True
        self.t += 1
        self.final = self.rng.normal(size=(self.num_envs, NUM_PRIV)).astype(np.float32)
        obs = self._obs()
        return obs, np.ones(self.num_envs, np.float32), done, {"time_outs": timeout, "final_privileged": self.final,
                                                               "unstable": unstable}


# ------------------------------------------------------------------ GAE, PPO, EMA, losses by hand
def test_gae_by_hand_with_timeout_and_termination():
    # γ = λ = 0.5. Robot 0: no end. Robot 1: time-out at t=1 with V(s_final) = 4. Robot 2: termination at t=1.
    rewards = torch.tensor([[1., 1, 1], [2, 1, 1], [3, 1, 1]])
    values = torch.tensor([[0.5, 1, 1], [1.0, 1, 1], [1.5, 1, 1]])
    dones = torch.tensor([[0., 0, 0], [0, 1, 1], [0, 0, 0]])
    timeout_values = torch.tensor([[0., 0, 0], [0, 4, 0], [0, 0, 0]])
    last = torch.tensor([2., 2, 2])
    adv, ret = D.compute_gae(rewards, values, dones, timeout_values, last, 0.5, 0.5)
    # robot 0: δ2 = 3 + .5*2 - 1.5 = 2.5; δ1 = 2 + .5*1.5 - 1 = 1.75, A1 = 1.75 + .25*2.5 = 2.375;
    #          δ0 = 1 + .5*1 - .5 = 1, A0 = 1 + .25*2.375 = 1.59375
    # robot 1: A2 = 1 + .5*2 - 1 = 1; t=1 time-out: r = 1 + .5*4 = 3, A1 = 3 - 1 = 2; A0 = .5 + .25*2 = 1
    # robot 2: A2 = 1; t=1 termination: A1 = 1 - 1 = 0; A0 = .5 + .25*0 = .5
    expected = torch.tensor([[1.59375, 1.0, 0.5], [2.375, 2.0, 0.0], [2.5, 1.0, 1.0]])
    assert torch.allclose(adv, expected, atol=1e-6)
    assert torch.allclose(ret, expected + values, atol=1e-6)


def test_ppo_clip_loss_by_hand():
    ratio = torch.tensor([1.5, 0.5, 1.1, 0.7])
    adv = torch.tensor([1., 1., -1., -1.])
    # min(r A, clip(r, .8, 1.2) A) = [1.2, 0.5, -1.1, -0.8], mean -0.05 -> loss +0.05
    loss = D.ppo_clip_loss(ratio.log(), torch.zeros(4), adv, 0.2)
    assert loss.item() == pytest.approx(0.05, abs=1e-6)


def test_gaussian_log_prob_matches_torch():
    mean, log_std, a = torch.randn(5, A), torch.randn(A), torch.randn(5, A)
    ref = torch.distributions.Normal(mean, log_std.exp()).log_prob(a).sum(-1)
    assert torch.allclose(D.gaussian_log_prob(a, mean, log_std), ref, atol=1e-5)


def test_ema_step_is_exact():
    online, target = torch.nn.Linear(1, 2, bias=False), torch.nn.Linear(1, 2, bias=False)
    with torch.no_grad():
        target.weight.copy_(torch.tensor([[4.], [8.]]))
        online.weight.copy_(torch.tensor([[0.], [4.]]))
    D.ema_update(target, online, tau=0.75)      # 0.75*[4, 8] + 0.25*[0, 4] = [3, 7]
    assert torch.equal(target.weight, torch.tensor([[3.], [7.]]))
    assert torch.equal(online.weight, torch.tensor([[0.], [4.]]))
    old, new = torch.randn(2, 1), torch.randn(2, 1)
    with torch.no_grad():
        target.weight.copy_(old)
        online.weight.copy_(new)
    D.ema_update(target, online, tau=0.9)
    assert torch.equal(target.weight, 0.9 * old + (1 - 0.9) * new)


def test_l_moment_and_l_mse_by_hand():
    p = torch.tensor([[3., 4.], [1., 0.]])
    z_hat = torch.tensor([[0., 2.], [5., 0.]])
    # sample 0: [.6, .8] - [0, 1] = [.6, -.2] -> .4 (= 2 - 2 cos, cos = .8); sample 1: 0
    assert D.l_moment(p, z_hat).item() == pytest.approx(0.2, abs=1e-6)
    assert D.l_mse(torch.tensor([[1., 2.], [0., 0.]]), torch.zeros(2, 2)).item() == pytest.approx(2.5)


def test_running_norm_merges_batches():
    n = RunningNorm(1, clip=100.0)
    n.update(torch.tensor([[1.], [3.]]))
    n.update(torch.tensor([[5.]]))
    assert n.mean.item() == pytest.approx(3.0)
    assert n.var.item() == pytest.approx(8 / 3)
    assert n(torch.tensor([[3. + math.sqrt(8 / 3)]])).item() == pytest.approx(1.0, abs=1e-4)


def test_world_model_architectures():
    wm = WorldModel("res", 7, 5, 16, 2)
    blocks = [m for m in wm.net if isinstance(m, DenseLNSwishBlock)]
    assert len(blocks) == 2
    kinds = [type(m).__name__ for m in blocks[0].f]
    assert kinds == ["Linear", "LayerNorm", "SiLU"] * 4          # eq. 6: four Dense-LayerNorm-Swish units
    assert not any(isinstance(m, torch.nn.LayerNorm) for m in WorldModel("resnet", 7, 5, 16, 2).modules())
    assert any(isinstance(m, PlainResBlock) for m in WorldModel("resnet", 7, 5, 16, 2).modules())
    assert sum(isinstance(m, torch.nn.Linear) for m in WorldModel("mlp", 7, 5, 16, 2).modules()) == 4
    assert WorldModel("res", 7, 5, 16, 2)(torch.randn(3, 3), torch.randn(3, 4)).shape == (3, 5)
    with pytest.raises(ValueError, match="world_model"):
        WorldModel("transformer", 7, 5, 16, 2)


# ------------------------------------------------------------------ gradient routing
def _grads(module):
    return [p.grad for p in module.parameters()]


def test_l_pred_reaches_teacher_encoder_and_world_model_only():
    cfg, ag, tr = make()
    L = D.loss_pred(ag, torch.randn(9, NUM_PRIV), torch.randn(9, A), torch.randn(9, NUM_PRIV),
                    torch.ones(9, dtype=torch.bool))
    L.backward()
    for m in (ag.teacher_encoder, ag.world_model):
        assert all(g is not None and g.abs().sum() > 0 for g in _grads(m))
    for m in (ag.actor, ag.critic, ag.student_encoder, ag.predictor):
        assert all(g is None for g in _grads(m))
    # the 'wm' optimizer holds exactly θᵗ and ω: a step leaves the actor-critic fixed
    ids = {id(p) for p in tr.params["wm"]}
    assert ids == {id(p) for m in (ag.teacher_encoder, ag.world_model) for p in m.parameters()}


def test_l_pred_is_eq5_over_valid_transitions_only():
    cfg, ag, tr = make()
    s, a, nxt = torch.randn(3, NUM_PRIV), torch.randn(3, A), torch.randn(3, NUM_PRIV)
    nxt[1] = float("nan")                       # a reset robot's "next state" may be anything
    valid = torch.tensor([True, False, True])
    with torch.no_grad():
        pred = ag.world_model(ag.teacher_encoder(s), s, a)
        expected = ((pred[0] - nxt[0]).square().sum() + (pred[2] - nxt[2]).square().sum()) / 2
        assert D.loss_pred(ag, s, a, nxt, valid).item() == pytest.approx(expected.item(), rel=1e-6)
    # in the update, only an unstable simulation's row is invalid (FakeEnv: robot 2 at t=2); a time-out's
    # final_privileged (robot 1 at t=1) is its real successor and is trained on
    buf = _rollout(tr, FakeEnv())
    assert buf.wm_valid[1, 1] == 1 and buf.wm_valid[2, 2] == 0 and buf.wm_valid.sum() == buf.wm_valid.numel() - 1
    buf.next_priv[2, 2] = float("nan")
    assert math.isfinite(tr.update(buf)["loss_pred"])


def test_student_losses_reach_student_and_predictor_never_teacher():
    cfg, ag, tr = make()
    h, s = torch.randn(9, H, NUM_OBS), torch.randn(9, NUM_PRIV)
    with torch.no_grad():
        z_t = ag.teacher_encoder(s)
    parts = D.loss_student(ag, ag.student_encoder(h), h, z_t, lam=0.5)
    parts["loss_student"].backward()
    assert parts["loss_student"].item() == pytest.approx(parts["loss_moment"].item() + 0.5 * parts["loss_mse"].item(),
                                                         rel=1e-6)
    for m in (ag.student_encoder, ag.predictor):
        assert all(g is not None and g.abs().sum() > 0 for g in _grads(m))
    for m in (ag.teacher_encoder, ag.target_encoder, ag.actor, ag.critic, ag.world_model):
        assert all(g is None for g in _grads(m))


def test_action_targets_by_hand_and_they_move_the_student_encoder_alone():
    """Not in the paper (algorithm.lambda_action): L_act = mean over rows of ‖π(zˢ, o) − π(zᵗ, o)‖², zero where the
    student latent is the teacher's; in an update only θˢ (and ξ, θ̂ˢ) move, and the term is logged."""
    cfg, ag, tr = make()
    h, o = torch.randn(5, H, NUM_OBS), torch.randn(5, NUM_OBS)
    with torch.no_grad():
        z_s = ag.student_encoder(h)
        a_t = ag.actor(z_s, o) + torch.tensor([1.0, -2.0, 0.0, 0.5])      # a target 1² + 2² + 0.5² = 5.25 away
    assert D.loss_action(ag, z_s, o, a_t).item() == pytest.approx(5.25, rel=1e-5)
    with torch.no_grad():
        a_t = ag.actor(z_s, o)
    assert D.loss_action(ag, z_s, o, a_t).item() == pytest.approx(0.0, abs=1e-10)
    cfg, ag, tr = make(8, "algorithm.lr_ppo=0.0", "algorithm.lr_wm=0.0", "algorithm.desired_kl=null",
                       "algorithm.lambda_action=2.0", "algorithm.momentum_target=false")   # w/o MT: L_mse + 2 L_act
    buf = _rollout(tr, FakeEnv())
    snaps = {n: _snapshot(getattr(ag, n)) for n in ("teacher_encoder", "actor", "critic", "student_encoder")}
    logs = tr.update(buf)
    assert logs["loss_action"] > 0
    assert logs["loss_student"] == pytest.approx(logs["loss_mse"] + 2.0 * logs["loss_action"], rel=1e-5)
    for n in ("teacher_encoder", "actor", "critic"):
        assert _same(getattr(ag, n), snaps[n]), n
    assert not _same(ag.student_encoder, snaps["student_encoder"])
    cfg, ag, tr = make(8, "algorithm.momentum_target=false")       # 0: the paper's student step, the gap only logged
    logs = tr.update(_rollout(tr, FakeEnv()))
    assert logs["loss_action"] > 0 and logs["loss_student"] == pytest.approx(logs["loss_mse"], rel=1e-6)


def _snapshot(module):
    return [p.detach().clone() for p in module.parameters()]


def _same(module, snap):
    return all(torch.equal(p, q) for p, q in zip(module.parameters(), snap))


def _rollout(tr, env):
    buf, _ = tr.collect(env, env.reset())
    return buf


def test_update_routes_each_loss_to_its_own_networks():
    # Only β > 0: the student phase must not move θᵗ, the actor or the critic.
    cfg, ag, tr = make(8, "algorithm.lr_ppo=0.0", "algorithm.lr_wm=0.0", "algorithm.desired_kl=null")
    buf = _rollout(tr, FakeEnv())
    snaps = {n: _snapshot(getattr(ag, n)) for n in ("teacher_encoder", "actor", "critic", "world_model",
                                                     "student_encoder", "predictor", "target_encoder")}
    tr.update(buf)
    for n in ("teacher_encoder", "actor", "critic", "world_model"):
        assert _same(getattr(ag, n), snaps[n]), n
    for n in ("student_encoder", "predictor", "target_encoder"):
        assert not _same(getattr(ag, n), snaps[n]), n
    # Only α_ppo, α_wm > 0: L^{ppo,s} acts on the detached zˢ, so θˢ and ξ stay put.
    cfg, ag, tr = make(8, "algorithm.lr_student=0.0")
    buf = _rollout(tr, FakeEnv())
    snaps = {n: _snapshot(getattr(ag, n)) for n in ("student_encoder", "predictor", "teacher_encoder", "actor")}
    tr.update(buf)
    assert _same(ag.student_encoder, snaps["student_encoder"]) and _same(ag.predictor, snaps["predictor"])
    assert not _same(ag.teacher_encoder, snaps["teacher_encoder"]) and not _same(ag.actor, snaps["actor"])


def test_kl_schedule_also_limits_the_world_models_teacher_encoder_step():
    cfg, ag, tr = make(8, "algorithm.lr_ppo=1.0e-3", "algorithm.lr_wm=2.0e-3", "algorithm.desired_kl=0.01")
    wm = tr.optimizers["wm"].param_groups
    assert [g["lr"] for g in wm] == [1e-3, 2e-3]                     # θᵗ at min(α_wm, α_ppo), ω at α_wm
    assert {id(p) for p in wm[0]["params"]} == {id(p) for p in ag.teacher_encoder.parameters()}
    tr._adapt_lr(0.05)                                               # KL > 2·target: α_ppo / 1.5
    assert tr.optimizers["ppo"].param_groups[0]["lr"] == pytest.approx(1e-3 / 1.5)
    assert tr.optimizers["value"].param_groups[0]["lr"] == pytest.approx(1e-3 / 1.5)
    assert wm[0]["lr"] == pytest.approx(1e-3 / 1.5) and wm[1]["lr"] == 2e-3
    for _ in range(5):
        tr._adapt_lr(0.001)                                          # KL < target/2: α_ppo · 1.5, θᵗ capped at α_wm
    assert wm[0]["lr"] == 2e-3 and tr.optimizers["ppo"].param_groups[0]["lr"] > 2e-3


# ------------------------------------------------------------------ rollout storage
def test_collect_groups_history_and_timeout_bootstrap():
    cfg, ag, tr = make(8)
    with torch.no_grad():                       # make the target differ from the online student encoder
        for p in ag.target_encoder.parameters():
            p.add_(1.0)
    env = FakeEnv(8)
    assert tr.is_student.tolist() == [i < 2 for i in range(8)]       # the first ceil(8 / 4) robots
    finals = []
    buf, _ = tr.collect(env, env.reset(), on_step=lambda *a: finals.append(env.final.copy()))
    # time-out of robot 1 at t=1: V_φ(final state), with the normalizer as it was then (stats only grow
    # within collect, so recompute from the stored next_priv, which used the same normalizer)
    with torch.no_grad():
        v_final = ag.critic(buf.next_priv[1, 1:2])
    assert buf.timeout_values[1, 1].item() == pytest.approx(v_final.item(), rel=1e-5)
    assert buf.timeout_values.count_nonzero() == 1
    assert buf.dones[1, 1] == 1 and buf.dones[2, 2] == 1
    # students act through the online student encoder, teachers through the teacher encoder
    with torch.no_grad():
        m_s = ag.actor(ag.student_encoder(buf.hist[0, 0:1]), buf.obs[0, 0:1])
        m_t = ag.actor(ag.teacher_encoder(buf.priv[0, 2:3]), buf.obs[0, 2:3])
    assert torch.allclose(buf.mean[0, 0:1], m_s, atol=1e-6) and torch.allclose(buf.mean[0, 2:3], m_t, atol=1e-6)
    assert buf.hist.shape == (4, 8, H, NUM_OBS)
    np.testing.assert_allclose(buf.terrain_label[0], env.terrain_label)
    # the buffer is reused: the next rollout (no time-outs in it) must not keep the old bootstrap value
    buf, _ = tr.collect(env, env.reset(), buf)
    assert buf.timeout_values.count_nonzero() == 0


def test_methods_build_the_right_networks():
    nets = {m: set(make(8, *METHODS_OFF[m])[1].networks()) for m in ("cts", "rma", "robust")}
    assert "student_encoder" in nets["cts"] and "world_model" not in nets["cts"] and "predictor" not in nets["cts"]
    assert "student_encoder" not in nets["rma"] and "teacher_encoder" in nets["rma"]
    assert "teacher_encoder" not in nets["robust"] and "priv_norm" not in nets["robust"]
    full = set(make(8)[1].networks())
    assert {"target_encoder", "predictor", "world_model", "teacher_encoder", "student_encoder"} <= full
    _, ag, tr = make(8, *METHODS_OFF["rma"])
    assert not tr.is_student.any() and "student" not in tr.optimizers
    with pytest.raises(ValueError, match="requires algorithm.world_model=off"):
        D.resolve_variant(config("algorithm.method=cts")["algorithm"])
    with pytest.raises(ValueError, match="algorithm.method"):
        D.resolve_variant(config("algorithm.method=sac")["algorithm"])


def test_every_variant_updates_with_its_own_losses():
    # the baselines are Agent variants: collect and update run them alike, each logging the losses it has
    tags = {}
    for m in METHODS_OFF:
        cfg, ag, tr = make(8, *METHODS_OFF[m])
        logs = tr.update(_rollout(tr, FakeEnv()))
        assert all(math.isfinite(v) for v in logs.values()), m
        tags[m] = {k for k in logs if k.startswith("loss_")}
    assert tags["dynawm"] == {"loss_pred", "loss_ppo_t", "loss_ppo_s", "loss_value", "loss_mse", "loss_moment",
                              "loss_student", "loss_action"}
    assert tags["cts"] == {"loss_ppo_t", "loss_ppo_s", "loss_value", "loss_mse", "loss_student", "loss_action"}
    assert tags["rma"] == tags["robust"] == {"loss_ppo_t", "loss_value"}
    # robust: PPO trains its history encoder, and the critic sees the history
    _, ag, tr = make(8, *METHODS_OFF["robust"])
    assert {id(p) for p in tr.params["ppo"]} == {id(p) for m in (ag.student_encoder, ag.actor) for p in m.parameters()}
    h = torch.randn(5, H, NUM_OBS)
    assert torch.equal(ag.value(None, h), ag.critic(h))


def test_every_row_of_both_groups_lands_in_a_minibatch():
    # 8 robots (2 students) x 4 steps: 24 teacher rows, 8 student rows; 16 minibatches. torch.chunk cut the groups
    # into 12 and 8 pieces, and zip over them stopped after 8: a third of the teacher rows never reached a step.
    cfg, ag, tr = make(8, "algorithm.num_minibatches=16")
    buf = _rollout(tr, FakeEnv())
    D_t, D_s = tr.datasets(buf)
    assert (len(D_t), len(D_s)) == (24, 8)
    D_t.obs[:, 0], D_s.obs[:, 0] = torch.arange(24.0), torch.arange(8.0)     # row ids
    for M, count in ((16, 16), (32, 24), (3, 3)):     # 32: both groups have fewer rows than minibatches
        mbs = D.minibatches(M, D_t, D_s)
        assert len(mbs) == count
        for k, n in ((0, 24), (1, 8)):
            assert sorted(torch.cat([mb[k].obs[:, 0] for mb in mbs]).tolist()) == list(range(n))
    # in the update, each PPO step gets 1/M of each group, and every row of both once per epoch
    seen = []
    ppo_step = tr.ppo_step
    tr.ppo_step = lambda mb_t, mb_s, *a: seen.append((len(mb_t), len(mb_s))) or ppo_step(mb_t, mb_s, *a)
    logs = tr.update(buf)
    assert len(seen) == 16 * 2 and [sum(n) for n in zip(*seen)] == [24 * 2, 8 * 2]     # num_epochs 2
    assert all(math.isfinite(v) for v in logs.values())


def test_non_finite_loss_names_the_loss():
    cfg, ag, tr = make(8)
    buf = _rollout(tr, FakeEnv())
    buf.next_priv[0, 3, 0] = float("nan")
    with pytest.raises(D.NonFiniteLoss, match="loss_pred is nan"):
        tr.update(buf)
    cfg, ag, tr = make(8, "algorithm.world_model='off'")
    buf = _rollout(tr, FakeEnv())
    buf.rewards[0, 3] = float("inf")
    with pytest.raises(D.NonFiniteLoss, match="loss_ppo"):
        tr.update(buf)


# ------------------------------------------------------------------ checkpoints (checkpoint.py)
def test_checkpoint_round_trip_and_bad_files(tmp_path):
    cfg, ag, tr = make(8)
    env = FakeEnv()
    tr.update(_rollout(tr, env))
    layout = [["obs", NUM_OBS]]
    priv_layout = [["proprio", NUM_OBS], ["rest", NUM_PRIV - NUM_OBS]]
    cfg["env"]["observation"]["history_len"] = H
    ck = C.make_checkpoint(cfg, ag, 3, layout, priv_layout, A, trainer=tr, rng={"torch": torch.get_rng_state()},
                           env_state={"a": np.arange(3), "s": np.float64(2.5), "nested": {"b": np.ones(2, bool)}})
    path = str(tmp_path / "c.pt")
    C.save_checkpoint(path, ck)
    assert not os.path.exists(path + ".tmp")
    raw = torch.load(path, weights_only=True)
    assert set(raw["optimizer"]) == {"ppo", "value", "wm", "student"} and raw["iteration"] == 3
    assert C.from_saveable(raw["env_state"])["nested"]["b"].dtype == bool
    cfg2, ag2, _ = C.load_checkpoint(path)
    obs, hist, priv = torch.randn(5, NUM_OBS), torch.randn(5, H, NUM_OBS), torch.randn(5, NUM_PRIV)
    with torch.no_grad():
        assert torch.equal(ag2.act_student(hist, obs), ag.eval().act_student(hist, obs))
        assert torch.equal(ag2.act_teacher(priv, obs), ag.act_teacher(priv, obs))
        assert torch.equal(ag2.target_encoder(hist), ag.target_encoder(hist))
    slim = str(tmp_path / "slim.pt")
    C.main(["--slim", path, slim])
    assert not {"optimizer", "rng", "env_state"} & set(torch.load(slim, weights_only=True))
    C.load_checkpoint(slim)
    with pytest.raises(FileNotFoundError, match="not found"):
        C.load_checkpoint(str(tmp_path / "missing.pt"))
    (tmp_path / "text.pt").write_text("not a checkpoint")
    with pytest.raises(ValueError, match="not a DynaWM checkpoint"):
        C.load_checkpoint(str(tmp_path / "text.pt"))
    torch.save({"x": torch.zeros(1)}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a DynaWM checkpoint"):
        C.load_checkpoint(str(tmp_path / "other.pt"))
    bad = dict(raw, obs_layout=[["obs", NUM_OBS + 1]])
    torch.save(bad, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="does not match its config"):
        C.load_checkpoint(str(tmp_path / "bad.pt"))


def test_shipped_checkpoints_load():
    shipped = sorted(glob.glob(os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                                            "checkpoints", "*.pt")))
    assert shipped
    for path in shipped:
        cfg, ag, ck = C.load_checkpoint(path)
        assert ck["format_version"] == C.FORMAT_VERSION and set(ag.networks()) == set(ck["model"]), path


# ------------------------------------------------------------------ reference-hop aids (not in the paper)
def test_hop_bc_loss_by_hand_and_its_pull_on_the_actor():
    mean = torch.tensor([[1.0, 2.0], [3.0, 4.0]])
    ref = torch.tensor([[float("nan"), 1.0], [float("nan"), 6.0]])
    assert SA.hop_bc_loss(mean, ref).item() == pytest.approx(((2 - 1) ** 2 + (4 - 6) ** 2) / 2)
    assert SA.hop_bc_loss(mean, torch.full_like(mean, float("nan"))).item() == 0.0
    # off by default: no reference is stored or logged
    cfg, ag, tr = make(8)
    buf = _rollout(tr, FakeEnv())
    assert buf.ref_actions is None and "loss_hop_bc" not in tr.update(buf)
    # on: its own step (own optimizer, fixed rate) pulls robot 3's first mean action toward the reference 2.0,
    # which the same update without it (coefficient 0, same seed and rollout) does not
    moved = {}
    for coef in (100.0, 0.0):
        cfg, ag, tr = make(8, f"algorithm.hop_bc_coef={coef}", "algorithm.lr_hop_bc=0.01")
        env = FakeEnv()
        buf, _ = tr.collect(env, env.reset(), rollout_with_refs(ag, tr, env))
        assert torch.isnan(buf.ref_actions[:, [0, 1, 2, 4, 5, 6, 7]]).all() and (buf.ref_actions[:, 3, 0] == 2.0).all()
        with torch.no_grad():
            before = ag.actor(ag.teacher_encoder(buf.priv[:, 3]), buf.obs[:, 3])[:, 0]
        logs = tr.update(buf)
        with torch.no_grad():
            after = ag.actor(ag.teacher_encoder(buf.priv[:, 3]), buf.obs[:, 3])[:, 0]
        assert ("loss_hop_bc" in logs) == (coef > 0) and ("hop_bc" in tr.optimizers) == (coef > 0)
        moved[coef] = (after - before).mean().item()
    # hop_bc_actor_only: the imitation step holds the actor's parameters and not the teacher encoder's
    cfg, ag, tr = make(8, "algorithm.hop_bc_coef=1.0", "algorithm.hop_bc_actor_only=true")
    assert {id(p) for p in tr.params["hop_bc"]} == {id(p) for p in ag.actor.parameters()}
    cfg, ag, tr = make(8, "algorithm.hop_bc_coef=1.0")
    assert {id(p) for p in tr.params["hop_bc"]} == {id(p) for p in [*ag.teacher_encoder.parameters(),
                                                                    *ag.actor.parameters()]}
    assert moved[100.0] > 0.1 and abs(moved[0.0]) < 0.5 * moved[100.0]


def test_hop_anchor_loss_by_hand_and_it_keeps_the_rest_of_the_policy():
    mean = torch.tensor([[1.0, 2.0, 5.0], [3.0, 4.0, 7.0]])
    old = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    nan = float("nan")
    ref = torch.tensor([[nan, 1.0, nan], [nan, nan, nan]])
    # every entry but the reference's (row 0, column 1): (1^2 + 5^2 + 2^2 + 3^2 + 6^2) / 5
    assert SA.hop_anchor_loss(mean, ref, old).item() == pytest.approx((1 + 25 + 4 + 9 + 36) / 5)
    assert SA.hop_anchor_loss(mean, torch.ones_like(mean), old).item() == 0.0
    # in the update (same seed and rollout): the imitation moves robot 3's first mean action toward 2.0 with or
    # without the anchor, against the same update without imitation (coefficient 0); with the anchor, the other
    # teachers' mean actions end closer to the rollout's own (buf.mean) than without it. (When written: pulled 0.136
    # and 0.028; the others' mean |gap| to buf.mean 0.038 without, 0.010 with the anchor, 0.015 with no imitation:
    # FakeEnv's random observations do not let the actor tell robot 3 apart, so the anchor costs pull here.)
    after = {}
    for coef, anchor in ((0.0, 0.0), (100.0, 0.0), (100.0, 1000.0)):
        cfg, ag, tr = make(8, f"algorithm.hop_bc_coef={coef}", "algorithm.lr_hop_bc=0.01",
                           f"algorithm.hop_bc_anchor={anchor}")
        env = FakeEnv()
        buf, _ = tr.collect(env, env.reset(), rollout_with_refs(ag, tr, env))
        logs = tr.update(buf)
        assert ("loss_hop_anchor" in logs) == (coef > 0 and anchor > 0)
        with torch.no_grad():
            after[coef, anchor] = torch.stack([ag.actor(ag.teacher_encoder(buf.priv[:, i]), buf.obs[:, i])
                                               for i in range(8)], dim=1)            # (T, N, A)
    others = [i for i in range(8) if i != 3 and not tr.is_student[i]]
    pulled = {anchor: (after[100.0, anchor] - after[0.0, 0.0])[:, 3, 0].mean().item() for anchor in (0.0, 1000.0)}
    drift = {anchor: (after[100.0, anchor] - buf.mean)[:, others].abs().mean().item() for anchor in (0.0, 1000.0)}
    assert pulled[0.0] > 0.05 and pulled[1000.0] > 0.01
    assert drift[1000.0] < 0.5 * drift[0.0]


def test_hop_mix_schedule_by_hand():
    alg = {"hop_mix": 0.8, "hop_mix_iterations": [100, 300]}
    # 0.8 up to 100, then linearly to 0 at 300: 0.8 * (300 - 250) / 200 = 0.2 at 250
    got = [SA.hop_mix_weight(alg, i) for i in (1, 100, 200, 250, 300, 400)]
    assert got == pytest.approx([0.8, 0.8, 0.4, 0.2, 0, 0])
    assert SA.hop_mix_weight({"hop_mix": 0.5, "hop_mix_iterations": [50, 50]}, 49) == 0.5     # a step at 50
    assert SA.hop_mix_weight({"hop_mix": 0.0, "hop_mix_iterations": [0, 0]}, 1) == 0.0        # the paper
    with pytest.raises(ValueError, match="hop_mix must be in"):
        SA.hop_mix_weight({"hop_mix": 1.5, "hop_mix_iterations": [0, 10]}, 1)
    with pytest.raises(ValueError, match="hop_mix must be in"):
        SA.hop_mix_weight({"hop_mix": "half", "hop_mix_iterations": [0, 10]}, 1)
    with pytest.raises(ValueError, match=r"must be \[start, end\], got 5"):
        SA.hop_mix_weight({"hop_mix": 0.5, "hop_mix_iterations": 5}, 1)
    with pytest.raises(ValueError, match="start <= end"):
        SA.hop_mix_weight({"hop_mix": 0.5, "hop_mix_iterations": [10, 0]}, 1)


def test_gated_hop_mix_anneal_by_hand(monkeypatch):
    ungated = SA.HopMixAnneal()
    alg = {"hop_mix": 0.8, "hop_mix_iterations": [100, 300], "hop_mix_gate": 0.0}
    assert [ungated.weight(alg, i) for i in (1, 100, 250, 400)] == [SA.hop_mix_weight(alg, i) for i in (1, 100, 250, 400)]

    monkeypatch.setattr(SA.HopMixAnneal, "EMA", 1.0)          # no smoothing: the running climb is the last one
    alg = {"hop_mix": 1.0, "hop_mix_iterations": [2, 6], "hop_mix_gate": 0.9}
    a, got = SA.HopMixAnneal(), []
    # the climbs observed after iterations 1..7; from iteration 3 the anneal advances only while the climb before
    # the iteration is >= 0.9 x the best before it since 3
    for it, climb in zip(range(1, 8), (0.5, 0.6, 0.5, 0.55, 0.7, 0.1, "")):
        got.append(a.weight(alg, it))
        a.observe(climb)
        if it == 4:
            saved = a.state_dict()
    # 1, 2: before the anneal; 3: 0.6 (best 0.6) open -> 0.75; 4: 0.5 < 0.54 held; 5: 0.55 open -> 0.5;
    # 6: 0.7 (best 0.7) open -> 0.25; 7: 0.1 < 0.63 held; the quarter steps are (6 - 2) iterations of anneal
    assert got == pytest.approx([1.0, 1.0, 0.75, 0.75, 0.5, 0.25, 0.25])
    assert a.state_dict() == {"held": 2, "ema": 0.1, "best": 0.7}     # "" (no lane episode) changed nothing
    b = SA.HopMixAnneal()
    b.load_state_dict(saved)                                  # resumed after iteration 4: the same from 5 on
    again = []
    for it, climb in zip(range(5, 8), (0.7, 0.1, "")):
        again.append(b.weight(alg, it))
        b.observe(climb)
    assert again == pytest.approx(got[4:])
    # the reference stand-up's anneal reads its own keys (its signal is fallen_stood_up): the same sequence
    s, alg_s, got_s = SA.HopMixAnneal("standup_mix"), {"standup_mix": 1.0, "standup_mix_iterations": [2, 6],
                                                        "standup_mix_gate": 0.9}, []
    for it, stood in zip(range(1, 8), (0.5, 0.6, 0.5, 0.55, 0.7, 0.1, "")):
        got_s.append(s.weight(alg_s, it))
        s.observe(stood)
    assert got_s == pytest.approx(got)

    monkeypatch.setattr(SA.HopMixAnneal, "EMA", 0.05)
    c = SA.HopMixAnneal()
    c.observe(0.4)
    c.observe(0.6)
    assert c.ema == pytest.approx(0.95 * 0.4 + 0.05 * 0.6)


def test_collect_executes_the_mixed_action_and_stores_the_policys_own():
    class RecordingEnv(FakeEnv):
        def step(self, actions):
            self.executed.append(actions.copy())
            return super().step(actions)
    cfg, ag, tr = make(8)
    env = RecordingEnv()
    env.executed = []
    buf, _ = tr.collect(env, env.reset(), mix=0.25)
    executed, own = np.stack(env.executed), buf.actions.numpy()
    # robot 3, action 0 has the reference 2.0: 0.75 a + 0.25 * 2.0; every other entry is the policy's own a
    assert executed[:, 3, 0] == pytest.approx(0.75 * own[:, 3, 0] + 0.5, abs=1e-6)
    keep = np.ones(executed.shape, bool)
    keep[:, 3, 0] = False
    assert np.array_equal(executed[keep], own[keep])
    assert buf.ref_actions is None                       # mixing alone stores no reference


def test_collect_mixes_the_reference_standup_where_it_plays(tmp_path):
    """algorithm.standup_mix 0.5: robot 0 started lying on its back (its motion's first keyframe, 3.0 in every
    action, plays at episode step 0) executes 0.5 a + 1.5; every other robot (upright starts) its own a."""
    import json
    path = tmp_path / "refs.json"
    path.write_text(json.dumps({"states": {"back": {"actions": [[3.0] * A], "end_steps": [10],
                                                    "horizon_steps": 250}}}))

    class LyingEnv(FakeEnv):
        cfg, dt = {"init": {"fallen_states": ["back"]}}, 0.02
        start_state, episode_step, stood_up = np.array([0] + [-1] * 7), np.zeros(8, np.int64), np.zeros(8, bool)
        projected_gravity = np.tile([1.0, 0.0, 0.0], (8, 1))            # every robot on its side

        def step(self, actions):
            self.executed.append(actions.copy())
            return super().step(actions)
    cfg, ag, tr = make(8, "algorithm.standup_mix=0.5", f"algorithm.standup_ref={path}")
    env = LyingEnv()
    env.executed = []
    buf, _ = tr.collect(env, env.reset(), standup_mix=0.5)
    executed, own = np.stack(env.executed), buf.actions.numpy()
    assert executed[:, 0] == pytest.approx(0.5 * own[:, 0] + 1.5, abs=1e-6)
    assert np.array_equal(executed[:, 1:], own[:, 1:])
    assert buf.standup_refs is None                      # mixing alone stores no reference
    # algorithm.standup_bc_coef: its term in the PPO step pulls a lying teacher's (robot 3) mean toward the reference
    # 3.0, which the same update without it (coefficient 0, same seed and rollout) does not
    LyingEnv.start_state = np.array([-1, -1, -1, 0, -1, -1, -1, -1])
    moved = {}
    for coef in (100.0, 0.0):
        cfg, ag, tr = make(8, f"algorithm.standup_bc_coef={coef}", f"algorithm.standup_ref={path}",
                           "algorithm.desired_kl=null", "algorithm.lr_ppo=0.01", "algorithm.standup_bc_tilt=0.7")
        env = LyingEnv()
        env.executed = []
        buf, _ = tr.collect(env, env.reset())
        assert (buf.standup_refs is not None) == (coef > 0)
        if coef:
            assert (buf.standup_refs[:, 3] == 3.0).all() and torch.isnan(buf.standup_refs[:, [0, 1, 2, 4]]).all()
        with torch.no_grad():
            before = ag.actor(ag.teacher_encoder(buf.priv[:, 3]), buf.obs[:, 3])
        logs = tr.update(buf)
        with torch.no_grad():
            after = ag.actor(ag.teacher_encoder(buf.priv[:, 3]), buf.obs[:, 3])
        assert ("loss_standup_bc" in logs) == (coef > 0) and "loss_hop_bc" not in logs
        moved[coef] = (after - before).mean().item()
    assert moved[100.0] > moved[0.0] + 0.05
    # algorithm.standup_bc_tilt: a robot tilted less than it (0.5 < 0.7) is not imitated
    LyingEnv.projected_gravity = np.tile([0.5, 0.0, -0.87], (8, 1))   # upright side up
    cfg, ag, tr = make(8, "algorithm.standup_bc_coef=1.0", f"algorithm.standup_ref={path}",
                       "algorithm.standup_bc_tilt=0.7")
    env = LyingEnv()
    env.executed = []
    buf, _ = tr.collect(env, env.reset())
    assert torch.isnan(buf.standup_refs).all()


def rollout_with_refs(ag, tr, env):
    """A rollout buffer that stores the reference actions whatever the coefficient (to compare with 0)."""
    buf = D.Rollout(ag, tr.alg["num_steps"], env.num_envs, A, "cpu")
    buf.ref_actions = torch.full((tr.alg["num_steps"], env.num_envs, A), float("nan"))
    return buf


def test_the_temporal_student_encoder_reads_time_in_order_and_trains():
    """policy.student_encoder_type tcn at H = 50 (RMA's layers): (N, 50, 30) -> (N, 32) unit latents; the output
    depends on the order of the steps (a flattened MLP would too, a mean over time would not), the target encoder is
    a copy, and a too-short history is refused in one line."""
    cfg = CFG.load_config(None, ["policy.student_encoder_type=tcn"])
    agent = D.Agent(cfg, 30, 40, 50, 8)
    enc = agent.student_encoder
    assert isinstance(enc, N.TemporalEncoder) and isinstance(agent.target_encoder, N.TemporalEncoder)
    x = torch.randn(4, 50, 30)
    z = enc(x)
    assert z.shape == (4, 32) and torch.allclose(z.norm(dim=1), torch.ones(4), atol=1e-5)
    assert not torch.allclose(enc(x.flip(1)), z, atol=1e-4)
    assert enc.head.in_features == 32 * 3                 # 50 -> (50 - 8) // 4 + 1 = 11 -> 7 -> 3 steps
    loss = (enc(x) - 1).square().mean()
    loss.backward()
    assert all(p.grad is not None for p in enc.parameters())
    with pytest.raises(ValueError, match="history_len=20 is too short"):
        D.Agent(cfg, 30, 40, 20, 8)
    with pytest.raises(ValueError, match="expected mlp or tcn"):
        D.Agent(CFG.load_config(None, ["policy.student_encoder_type=gru"]), 30, 40, 50, 8)


def test_a_robot_that_is_down_holds_its_exploration_noise_for_standup_noise_hold_s():
    """algorithm.standup_noise_hold_s 0.1 at dt 0.02: robot 0, down throughout, draws its ε = (a - μ) / σ every 5
    steps and holds it between; robot 4, upright, draws at every step; with 0 (the paper) robot 0 draws at every step
    too. A new rollout draws afresh."""
    class DownEnv(FakeEnv):
        dt = 0.02
        down = np.array([True] + [False] * 7)

    for hold, blocks in ((0.1, True), (0.0, False)):
        cfg, ag, tr = make(8, f"algorithm.standup_noise_hold_s={hold}", "algorithm.num_steps=12")
        env = DownEnv()
        buf, _ = tr.collect(env, env.reset())
        eps = ((buf.actions - buf.mean) / buf.log_std.exp()).numpy()          # (T, N, A)
        same = np.all(np.isclose(eps[1:], eps[:-1]), axis=2)                   # (T - 1, N): ε kept from the step before
        want = np.array([t % 5 != 0 for t in range(1, 12)]) if blocks else np.zeros(11, bool)
        assert same[:, 0].tolist() == want.tolist(), hold
        assert not same[:, 4].any()
        if blocks:
            first = eps[0, 0].copy()
            buf, _ = tr.collect(env, env.reset())
            assert not np.allclose(((buf.actions - buf.mean) / buf.log_std.exp()).numpy()[0, 0], first)


def test_a_robot_that_is_down_samples_with_standup_std_scale_and_ppo_scores_that_distribution():
    """algorithm.standup_std_scale 4: robots 0 (a student) and 5 (a teacher) are down throughout and sample with σ x 4,
    the others with σ; buf.log_prob is the Gaussian's with log σ + log 4 on their rows. The PPO step scores the same
    distribution: with no step taken (α_ppo 0) the ratio is 1 on every row, so each group's clipped loss is -mean(Â)."""
    class DownEnv(FakeEnv):
        dt = 0.02
        down = np.array([True, False, False, False, False, True, False, False])

    cfg, ag, tr = make(8, "algorithm.standup_std_scale=4.0", "algorithm.num_steps=24", "algorithm.lr_ppo=0.0",
                       "algorithm.desired_kl=null")
    env = DownEnv()
    buf, _ = tr.collect(env, env.reset())
    eps = ((buf.actions - buf.mean) / buf.log_std.exp()).numpy()                 # in units of the actor's σ
    spread = eps.std(axis=(0, 2))                                                 # per robot, 24 steps x 8 actions
    assert 3.0 < spread[0] < 5.0 and 3.0 < spread[5] < 5.0 and (spread[[1, 2, 3, 4, 6, 7]] < 1.5).all()
    offset = torch.from_numpy(DownEnv.down).float()[None, :, None] * np.log(4.0)
    expected = D.gaussian_log_prob(buf.actions, buf.mean, buf.log_std + offset)
    assert torch.allclose(buf.log_prob, expected, atol=1e-5)
    D_t, D_s = tr.datasets(buf)
    out = tr.ppo_step(D_t, D_s, buf)
    assert out["loss_ppo_t"] == pytest.approx(-D_t.adv.mean().item(), abs=1e-5)
    assert out["loss_ppo_s"] == pytest.approx(-D_s.adv.mean().item(), abs=1e-5)


def test_the_standup_memory_keeps_the_last_window_of_segments_that_went_from_down_to_upright():
    """StandupMemory, window 4: robot 0 is down for steps 0-5 and upright at step 6, so its rows of steps 2-5 are
    stored, oldest first; robot 1 is upright throughout (nothing); robot 2 is tilted but never down, then upright
    (nothing); robot 3 crouches (not upright, not down) at steps 0-2, is down at 3-4 and upright at 5: its rows of
    steps 3-4 alone. Robot 0's second segment ends in a new episode before it is upright (dropped)."""
    from standup_sil import StandupMemory
    mem = StandupMemory(4, window=4, capacity=10, is_student=torch.tensor([True, False, False, False]))

    def step(t, upright, new, down):
        rows = {"obs": torch.full((4, 2), float(t)), "priv": None,
                "actions": torch.arange(4.0)[:, None] + 10.0 * t}      # robot i's action at step t: 10 t + i
        mem.observe(np.array(upright), np.array(new), np.array(down), rows)

    for t in range(6):
        step(t, [False, True, t >= 3, t >= 5], [t == 0] * 4, [True, False, False, t in (3, 4)])
    assert mem.size == 2 and mem.memory["actions"][:2, 0].tolist() == [33.0, 43.0]
    assert not mem.memory["is_student"][:2].any()
    step(6, [True] * 4, [False] * 4, [False] * 4)
    assert mem.size == 6 and mem.segments == 2 and set(mem.memory) == {"obs", "actions", "is_student"}
    assert mem.memory["actions"][2:6, 0].tolist() == [20.0, 30.0, 40.0, 50.0]
    assert mem.memory["obs"][2:6, 0].tolist() == [2.0, 3.0, 4.0, 5.0] and mem.memory["is_student"][2:6].all()
    for t in range(7, 9):
        step(t, [False, True, True, True], [False] * 4, [True, False, False, False])
    step(9, [True] * 4, [True, False, False, False], [False] * 4)      # reset to an upright start: dropped
    assert mem.size == 6 and mem.segments == 2
    batch = mem.sample(50, "cpu")
    assert set(batch["actions"][:, 0].tolist()) <= {20.0, 30.0, 40.0, 50.0, 33.0, 43.0} and batch["obs"].shape == (50, 2)


def test_the_standup_memory_drops_a_stand_up_slower_than_its_limit():
    """algorithm.standup_sil_max_s as max_len = 3 steps: robot 0 is down for 5 steps before it is upright (too slow,
    dropped and counted), robot 1 for 2 (kept: its two rows); robot 1 then rocks through 3 steps down, not past the
    limit, so that segment is kept as well."""
    from standup_sil import StandupMemory
    mem = StandupMemory(2, window=4, capacity=10, is_student=torch.tensor([False, False]), max_len=3)
    downs = [[True, True], [True, True], [True, False], [True, False], [True, False], [False, False],
             [False, True], [False, True], [False, True], [False, False]]
    for t, down in enumerate(downs):
        upright = [not d for d in down]
        upright[0] = t >= 5
        mem.observe(np.array(upright), np.array([t == 0] * 2), np.array(down),
                    {"actions": torch.tensor([[10.0 * t], [10.0 * t + 1]])})
    assert (mem.segments, mem.too_slow, mem.size) == (2, 1, 5)
    assert mem.memory["actions"][:5, 0].tolist() == [1.0, 11.0, 61.0, 71.0, 81.0]


def test_the_standup_memory_keeps_the_fastest_share_of_each_lying_kind():
    """algorithm.standup_sil_fastest = 0.5: four robots go down at step 0 and are upright after 2, 4, 6 and 3 steps.
    Stored in the order they get up, each against the median of its kind's stand-ups so far (itself counted). Kinds
    [0, 0, 1, 1]: robot 0 (2 ≤ 2) kept, robot 3 (3 ≤ 3) kept, robot 1 (4 > median(2, 4) = 3) and robot 2
    (6 > 4.5) dropped. One kind for all: robot 3 is measured against robot 0's quicker stand-up (3 > 2.5), dropped.
    And stair_aids.lying_kind on hand-built gravity (base frame): on its back (-x), front (+x), right (-y) and left
    (+y) side, upside down; the signs are those of the fallen starts (test_env.GRAVITY_OF)."""
    from standup_sil import StandupMemory
    from stair_aids import lying_kind
    g = np.array([[-0.9, 0.1, -0.2], [0.95, -0.2, -0.1], [0.1, -0.9, -0.3], [0.2, 0.8, -0.4], [0.5, 0.1, 0.6]])
    assert lying_kind(g).tolist() == [0, 1, 2, 3, 4]
    ups = [2, 4, 6, 3]
    for kinds, stored, kept in (([0, 0, 1, 1], 2, [0.0, 10.0, 3.0, 13.0, 23.0]), ([0, 0, 0, 0], 1, [0.0, 10.0])):
        mem = StandupMemory(4, window=8, capacity=20, is_student=torch.zeros(4, dtype=torch.bool), fastest=0.5)
        for t in range(7):
            upright = np.array([t >= u for u in ups])
            mem.observe(upright, np.array([t == 0] * 4), ~upright,
                        {"actions": torch.tensor([[10.0 * t + i] for i in range(4)])}, kind=np.array(kinds))
        assert (mem.segments, mem.too_slow) == (stored, 4 - stored)
        assert mem.memory["actions"][:mem.size, 0].tolist() == kept


def test_standup_self_imitation_pulls_the_mean_toward_the_actions_that_got_a_robot_up():
    """algorithm.standup_sil_coef: robot 3 (a teacher) is down for the first 12 steps of a rollout and upright from
    step 12; its sampled actions of those steps enter the memory, and in the next update L_sil pulls its means there:
    the mean squared gap to them falls further than in the same update with the coefficient 0 (same seed, same
    rollouts), which logs no L_sil."""
    class UpEnv(FakeEnv):
        dt = 0.02

        def __init__(self):
            super().__init__()
            self.episode_step = np.ones(8, np.int64)
            self.down = np.zeros(8, bool)

        def is_upright(self):
            up = np.ones(8, bool)
            up[3] = self.t >= 12
            self.down[3] = self.t < 12
            return up

    gaps = {}
    for coef in (100.0, 0.0):
        cfg, ag, tr = make(8, f"algorithm.standup_sil_coef={coef}", "algorithm.num_steps=24",
                           "algorithm.desired_kl=null", "algorithm.lr_ppo=0.01")
        env = UpEnv()
        buf, _ = tr.collect(env, env.reset())
        obs, priv, act = buf.obs[:12, 3], buf.priv[:12, 3], buf.actions[:12, 3]
        if coef:
            assert tr.aids.memory.size == 12 and torch.equal(tr.aids.memory.memory["actions"][:12], act)
        gap = lambda: (ag.actor(ag.teacher_encoder(priv), obs) - act).square().mean().item()
        with torch.no_grad():
            before = gap()
        logs = tr.update(buf)
        with torch.no_grad():
            gaps[coef] = before - gap()
        assert ("loss_standup_sil" in logs) == (coef > 0)
    assert gaps[100.0] > gaps[0.0] + 0.05


def test_standup_aid_tilt_keeps_the_wide_exploration_off_a_down_robot_that_is_not_lying():
    """algorithm.standup_aid_tilt 0.7 with standup_std_scale 4: robots 0, 5 and 6 are down, robot 0 lying on its side
    (|g_xy| = 1), robot 5 upright with a base contact (|g_xy| = 0.2), robot 6 upside down (|g_xy| = 0.2, g_z > 0);
    robots 0 and 6 sample with σ x 4."""
    class DownEnv(FakeEnv):
        dt = 0.02
        down = np.array([True, False, False, False, False, True, True, False])
        projected_gravity = np.tile([0.2, 0.0, -0.98], (8, 1))
        projected_gravity[0] = [0.0, 1.0, 0.0]
        projected_gravity[6] = [0.2, 0.0, 0.98]

    cfg, ag, tr = make(8, "algorithm.standup_std_scale=4.0", "algorithm.standup_aid_tilt=0.7")
    buf, _ = tr.collect(DownEnv(), DownEnv().reset())
    want = torch.tensor([np.log(4.0)] + [0.0] * 5 + [np.log(4.0), 0.0], dtype=torch.float32)
    assert torch.allclose(buf.std_offset[:, :, 0], want.expand(buf.std_offset.shape[0], 8))
    spread = ((buf.actions - buf.mean) / buf.log_std.exp()).numpy().std(axis=(0, 2))
    assert 3.0 < spread[0] < 5.0 and spread[5] < 1.5


def test_the_standup_actor_drives_the_tilted_rows_and_their_losses_reach_it_alone():
    """policy.standup_actor_tilt 0.5: of raw o_t tilted |g_xy| = 0.6 (o_t[3:6] = (0.6, 0, -0.8)), at 0.22, and upside
    down (g = (0.05, 0, 0.99): |g_xy| small again), the first and the last are the stand-up actor's. On the first
    two: its mean there is that actor's (a constant 1 by its bias), the other row's the actor's; a loss on the tilted
    row reaches the stand-up actor alone (not θᵗ, not the actor), one on the other row never reaches it. Its rows
    sample with its own σ."""
    cfg, ag, tr = make(8, "policy.standup_actor_tilt=0.5")
    assert "standup_actor" in ag.networks()
    assert any(p is q for p in tr.params["ppo"] for q in ag.standup_actor.parameters())
    obs = torch.zeros(3, NUM_OBS)
    obs[:, 3:6] = torch.tensor([[0.6, 0.0, -0.8], [0.1, 0.2, -0.97], [0.05, 0.0, 0.99]])
    assert ag.standup_gate(obs).tolist() == [True, False, True]
    obs = obs[:2]
    priv = torch.randn(2, NUM_PRIV)
    with torch.no_grad():
        ag.standup_actor.net[-1].weight.zero_()
        ag.standup_actor.net[-1].bias.fill_(1.0)
        a = ag.act_teacher(priv, obs)
        plain = ag.actor(ag.teacher_latent(priv), ag.obs_norm(obs))
    assert torch.equal(a[0], torch.ones(A)) and torch.equal(a[1], plain[1])
    for row, reaches in ((0, {"standup_actor"}), (1, {"actor", "teacher_encoder"})):
        ag.zero_grad(set_to_none=True)
        mean = ag.mean_action(ag.teacher_latent(priv), ag.obs_norm(obs), ag.standup_gate(obs))
        mean[row].square().sum().backward()
        for name in ("standup_actor", "actor", "teacher_encoder"):
            got = any(p.grad is not None and p.grad.abs().sum() > 0 for p in getattr(ag, name).parameters())
            assert got == (name in reaches), (row, name)
    # the rollout keeps each row's gate of its raw o_t, and an update runs over both actors
    env = FakeEnv()
    obs0 = env.reset()
    buf, _ = tr.collect(env, obs0)
    assert torch.equal(buf.down[0], ag.standup_gate(torch.as_tensor(obs0["obs"])))
    snap = _snapshot(ag.standup_actor)
    logs = tr.update(buf)
    assert not _same(ag.standup_actor, snap)
    assert logs["standup_action_std"] == pytest.approx(ag.standup_actor.log_std.exp().mean().item())
    # its rows sample with its own σ, and their log-probabilities are that Gaussian's
    with torch.no_grad():
        ag.standup_actor.log_std.fill_(math.log(3.0))
    buf, _ = tr.collect(env, env.reset())
    assert buf.down.any() and (~buf.down).any()
    row_log_std = torch.where(buf.down[..., None], torch.tensor(math.log(3.0)), buf.log_std)
    assert torch.allclose(buf.log_prob, D.gaussian_log_prob(buf.actions, buf.mean, row_log_std), atol=1e-5)


def test_the_exported_policy_switches_to_the_standup_actor_as_the_agent_does():
    """export.deployed_module, traced as policy.pt is: on histories whose newest o_t is tilted 0.9 or 0.1, its actions
    equal Agent.act_student's, and the tilted rows differ from what the actor alone gives (the switch is traced,
    not frozen at the example's branch)."""
    import export
    cfg, ag, tr = make(8, "policy.standup_actor_tilt=0.5")
    with torch.no_grad():
        ag.standup_actor.net[-1].bias.fill_(1.0)
    hist = torch.randn(4, H, NUM_OBS)
    hist[:, -1, 3:6] = torch.tensor([[0.9, 0.0, -0.4], [0.1, 0.0, -0.99], [0.0, -0.9, -0.4], [0.05, 0.05, -0.99]])
    with warnings.catch_warnings():      # torch 2.x marks TorchScript deprecated (export.py does the same)
        warnings.simplefilter("ignore", DeprecationWarning)
        traced = torch.jit.trace(export.deployed_module(ag), torch.zeros(1, H, NUM_OBS))
    with torch.no_grad():
        want = ag.act_student(hist, hist[:, -1])
        alone = ag.actor(ag.student_latent(hist), ag.obs_norm(hist[:, -1]))
        got = traced(hist)
    assert torch.allclose(got, want, atol=1e-6)
    assert [bool((got[i] - alone[i]).abs().max() > 0.1) for i in range(4)] == [True, False, True, False]


def test_roa_pull_by_hand_adds_to_the_ppo_step_and_refuses_a_method_without_a_student():
    """Not in the paper (algorithm.lambda_roa): L_roa = mean over rows of ‖zᵗ − sg(zˢ)‖² on the teachers' rows; the
    PPO step's loss grows by λ_roa·L_roa, zˢ carries no gradient, and rma (no student) refuses the key."""
    z_t, z_s = torch.tensor([[1.0, 2.0], [0.0, 0.0]]), torch.tensor([[0.0, 0.0], [3.0, 4.0]])
    assert D.loss_roa(z_t, z_s).item() == pytest.approx((1 + 4 + 9 + 16) / 2)
    losses, logs = {}, {}
    for lam in (0.0, 2.0):
        cfg, ag, tr = make(8, f"algorithm.lambda_roa={lam}")
        buf = _rollout(tr, FakeEnv())
        D_t, D_s = tr.datasets(buf)
        tr._step = lambda name, tag, loss, lam=lam: losses.__setitem__(lam, loss.detach())
        logs[lam] = tr.ppo_step(D_t, D_s, buf)
    assert "loss_roa" not in logs[0.0] and not D_t.z_s.requires_grad
    with torch.no_grad():          # the same weights and rows in both arms: the gap is 2·L_roa, worked out here
        by_hand = (ag.teacher_encoder(D_t.priv) - ag.student_encoder(D_t.hist)).square().sum(-1).mean()
    assert logs[2.0]["loss_roa"] == pytest.approx(by_hand.item(), rel=1e-5) and by_hand > 0
    assert (losses[2.0] - losses[0.0]).item() == pytest.approx(2.0 * by_hand.item(), rel=1e-4)
    with pytest.raises(ValueError, match="lambda_roa"):
        make(8, *METHODS_OFF["rma"], "algorithm.lambda_roa=1.0")
