"""DynaWM: concurrent teacher-student PPO with a world-model regularizer and a momentum target encoder.

Reads top to bottom as the paper's Algorithm 1 (dynawm.tex §III): `DynaWM.collect` fills one rollout buffer for
both groups (robot i is a student if i % 4 == 0, the paper's 3000/1000 split), `DynaWM.update` runs
GAE (line 6), the epoch loop of world-model (eq. 5), PPO (eq. 2) and value (eq. 3) steps (lines 7-13), and
the student epochs with L_moment (eq. 9) + λ·L_mse (eq. 10) and the EMA of eq. 8 (lines 14-18).
Naming: b_ = whole rollout buffer, mb_ = one minibatch; θᵗ teacher encoder, θˢ student encoder,
θ̂ˢ momentum target encoder, ω world model, ξ predictor, φ critic, τ EMA decay, λ L_mse weight.
Paper contradictions and the choices made are listed in README.md ("Choices ... (training)").
"""
import copy
import hashlib
import math
import os
import pickle
import time
import zipfile
from collections import defaultdict

import numpy as np
import torch
from torch import nn
import torch.nn.functional as F

from networks import Actor, Critic, Encoder, RunningNorm, WorldModel, mlp, WORLD_MODELS

METHODS = ("dynawm", "cts", "rma", "robust")
FORMAT_VERSION = 1
NETWORKS = ("obs_norm", "priv_norm", "teacher_encoder", "student_encoder", "target_encoder", "predictor",
            "world_model", "actor", "critic")


class NonFiniteLoss(RuntimeError):
    """A loss became NaN or inf; the message names the loss."""


def resolve_variant(alg: dict) -> tuple:
    """(method, world_model, momentum_target) from the algorithm config, checked for consistency (§IV-B).

    cts = world_model off + momentum_target off; rma (teacher only) and robust (no privileged input) have
    neither a world model nor a student to distil.
    """
    method, wm, mt = alg["method"], alg["world_model"], alg["momentum_target"]
    if wm is False:                     # YAML 1.1 reads a bare `off` (config file or --set) as false
        wm = "off"
    if method not in METHODS:
        raise ValueError(f"algorithm.method: unknown method {method!r}, expected one of {METHODS}")
    if wm not in WORLD_MODELS:
        raise ValueError(f"algorithm.world_model: unknown world model {wm!r}, expected one of {WORLD_MODELS}")
    if not isinstance(mt, bool):
        raise ValueError(f"algorithm.momentum_target: expected true/false, got {mt!r}")
    if method != "dynawm" and (wm != "off" or mt):
        raise ValueError(f"algorithm.method={method} requires algorithm.world_model=off and "
                         f"algorithm.momentum_target=false (got {wm}, {mt}); use train.py --method {method}")
    return method, wm, mt


def variant_name(cfg: dict) -> str:
    """Short run name: 'dynawm-res-mt', 'dynawm-off-nomt', 'cts', 'rma', 'robust'."""
    method, wm, mt = resolve_variant(cfg["algorithm"])
    return f"dynawm-{wm}-{'mt' if mt else 'nomt'}" if method == "dynawm" else method


class Agent(nn.Module):
    """Every network of one variant plus the observation normalizers (API used by evaluate.py).

    Public methods take raw env observations and normalize inside. Networks a variant lacks are None:
    rma has no student encoder, robust no teacher encoder (its history encoder is trained by PPO).
    """

    def __init__(self, cfg: dict, num_obs: int, num_privileged: int, history_len: int, num_actions: int):
        super().__init__()
        pol, alg = cfg["policy"], cfg["algorithm"]
        self.method, self.wm_kind, self.momentum = resolve_variant(alg)
        self.num_obs, self.num_privileged, self.history_len = num_obs, num_privileged, history_len
        act, lat, unit = pol["activation"], pol["latent_dim"], pol["normalize_latent"]
        self.latent_dim = lat
        self.obs_norm = RunningNorm(num_obs, pol["obs_clip"])
        self.priv_norm = RunningNorm(num_privileged, pol["obs_clip"]) if self.method != "robust" else None
        self.teacher_encoder = (Encoder(num_privileged, pol["teacher_encoder"], lat, act, unit)
                                if self.method != "robust" else None)                            # E_θᵗ
        self.student_encoder = (Encoder(num_obs * history_len, pol["student_encoder"], lat, act, unit)
                                if self.method != "rma" else None)                               # E_θˢ
        self.target_encoder = self.predictor = None
        if self.momentum:
            self.target_encoder = copy.deepcopy(self.student_encoder).requires_grad_(False)      # E_θ̂ˢ
            self.predictor = mlp(lat, pol["predictor"], lat, act)                                # q_ξ
        self.world_model = None
        self.wm_sees_action = alg["world_model_sees_action"]
        if self.wm_kind != "off":                                                                # W_ω
            wm_in = lat + num_privileged + (num_actions if self.wm_sees_action else 0)
            self.world_model = WorldModel(self.wm_kind, wm_in, num_privileged,
                                          pol["world_model"]["width"], pol["world_model"]["num_blocks"])
        self.actor = Actor(lat, num_obs, pol["actor"], num_actions, act, pol["init_std"])         # θ, std
        critic_in = num_obs * history_len if self.method == "robust" else num_privileged
        self.critic = Critic(critic_in, pol["critic"], act)                                       # φ

    @property
    def has_student_group(self) -> bool:
        """CTS student robots exist (dynawm, cts); rma and robust train a single PPO group."""
        return self.method in ("dynawm", "cts")

    def networks(self) -> dict:
        """{name: module} of every network this variant has (checkpoint keys)."""
        return {n: getattr(self, n) for n in NETWORKS if getattr(self, n) is not None}

    # --- inputs already normalized (training code) ---
    def policy_latent(self, s_n: torch.Tensor, h_n: torch.Tensor) -> torch.Tensor:
        """The latent that PPO trains: E_θᵗ(s) (robust: the proprioceptive history encoder)."""
        return self.student_encoder(h_n) if self.method == "robust" else self.teacher_encoder(s_n)

    def value(self, s_n: torch.Tensor, h_n: torch.Tensor) -> torch.Tensor:
        """V_φ on privileged s_t (robust: on the proprioceptive history)."""
        return self.critic(h_n if self.method == "robust" else s_n)

    # --- raw env inputs (contract API) ---
    def teacher_latent(self, privileged: torch.Tensor) -> torch.Tensor:
        """zᵗ = E_θᵗ(s_t)."""
        if self.teacher_encoder is None:
            raise ValueError(f"method {self.method!r} has no teacher encoder")
        return self.teacher_encoder(self.priv_norm(privileged))

    def student_latent(self, obs_history: torch.Tensor) -> torch.Tensor:
        """zˢ = E_θˢ(o_{t:t-H}) from the online student encoder; obs_history is (N, H, num_obs), oldest first."""
        if self.student_encoder is None:
            raise ValueError(f"method {self.method!r} has no student encoder")
        return self.student_encoder(self.obs_norm(obs_history))

    def act_teacher(self, privileged: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """Deterministic teacher action actor(E_θᵗ(s), o)."""
        return self.actor(self.teacher_latent(privileged), self.obs_norm(obs))

    def act_student(self, obs_history: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """Deterministic deployed action actor(E_θˢ(o_hist), o) (§IV-D: student encoder + actor)."""
        return self.actor(self.student_latent(obs_history), self.obs_norm(obs))


# ---------------------------------------------------------------------------------------------------------
# Loss pieces (module functions so that tests can check each against the paper's formula)
# ---------------------------------------------------------------------------------------------------------
def gaussian_log_prob(a: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """log π(a) of a diagonal Gaussian, summed over action dims."""
    return (-0.5 * ((a - mean) / log_std.exp()).square() - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)


def compute_gae(rewards, values, dones, timeout_values, last_values, gamma: float, lam: float):
    """GAE (Alg. 1 line 6) over (T, N) tensors; returns (Â, R̂ = Â + V).

    A time-out is not a real end: its reward gets γ·V(final state) added (timeout_values holds V(s_final)
    at time-out steps, 0 elsewhere), and the chain is cut at every done as usual.
    """
    rewards = rewards + gamma * timeout_values
    adv = torch.zeros_like(rewards)
    gae = torch.zeros_like(last_values)
    for t in reversed(range(rewards.shape[0])):
        next_values = last_values if t == rewards.shape[0] - 1 else values[t + 1]
        not_done = 1.0 - dones[t]
        delta = rewards[t] + gamma * next_values * not_done - values[t]
        gae = delta + gamma * lam * not_done * gae
        adv[t] = gae
    return adv, adv + values


def ppo_clip_loss(log_prob, old_log_prob, adv, clip_eps: float) -> torch.Tensor:
    """−L^{ppo,i} of eq. 2 for one group: −mean(min(r·Â, clip(r, 1−ε, 1+ε)·Â)), r = π/π_old.

    (eq. 2 prints clip(r, 1+ε, 1−ε); the bounds are meant as [1−ε, 1+ε].)
    """
    ratio = (log_prob - old_log_prob).exp()
    return -torch.min(ratio * adv, ratio.clamp(1.0 - clip_eps, 1.0 + clip_eps) * adv).mean()


def l_moment(p: torch.Tensor, z_hat: torch.Tensor) -> torch.Tensor:
    """Eq. 9: ‖q_ξ(zˢ)/‖q_ξ(zˢ)‖₂ − ẑˢ/‖ẑˢ‖₂‖₂², averaged over the batch (= 2 − 2·cos)."""
    return (F.normalize(p, dim=-1) - F.normalize(z_hat, dim=-1)).square().sum(-1).mean()


def l_mse(z_s: torch.Tensor, z_t: torch.Tensor) -> torch.Tensor:
    """Eq. 10: ‖zˢ − zᵗ‖₂², averaged over the batch (z_t must come detached)."""
    return (z_s - z_t).square().sum(-1).mean()


def loss_pred(agent: Agent, s_n, a, s_next_n, valid) -> torch.Tensor:
    """Eq. 5: L_pred(θᵗ, ω) = E‖W_ω(zᵗ_t, s_t[, a_t]) − s_{t+1}‖², over transitions whose next state is real
    (valid: bool, False where the robot was reset; such rows may hold anything, even NaN, and are dropped).
    Gradients reach θᵗ and ω only."""
    z_t = agent.teacher_encoder(s_n)
    s_hat = agent.world_model(z_t, s_n, a) if agent.wm_sees_action else agent.world_model(z_t, s_n)
    target = torch.where(valid[:, None], s_next_n, s_hat.detach())     # invalid rows: zero error, zero gradient
    return (s_hat - target).square().sum(-1).sum() / valid.sum().clamp(min=1)


def loss_student(agent: Agent, h_n, z_t, lam: float) -> dict:
    """Alg. 1 line 16: L_s = L_moment + λ·L_mse (with momentum target), or L_mse alone (w/o MT, CTS).

    z_t is the detached teacher latent. The target branch runs under no_grad: only θˢ and ξ get gradients.
    """
    z_s = agent.student_encoder(h_n)
    out = {"loss_mse": l_mse(z_s, z_t)}
    if agent.momentum:
        with torch.no_grad():
            z_hat = agent.target_encoder(h_n)                                 # ẑˢ = E_θ̂ˢ(o_{t:t-H})
        out["loss_moment"] = l_moment(agent.predictor(z_s), z_hat)
        out["loss_student"] = out["loss_moment"] + lam * out["loss_mse"]
    else:
        out["loss_student"] = out["loss_mse"]
    return out


def hop_bc_loss(mean: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """Mean of (mean - ref)^2 over the entries where the reference is defined (not NaN); 0 where none is.
    Not in the paper: a behaviour-cloning pull toward env.hop_ref_actions (algorithm.hop_bc_coef)."""
    valid = ~torch.isnan(ref)
    gap = torch.where(valid, mean - torch.nan_to_num(ref), torch.zeros_like(mean))
    return gap.square().sum() / valid.sum().clamp(min=1)


def hop_anchor_loss(mean: torch.Tensor, ref: torch.Tensor, old_mean: torch.Tensor) -> torch.Tensor:
    """Mean of (mean - old_mean)^2 over the entries where the reference is NaN (every action of a row outside its
    zones, the wheels and abads inside them); 0 where there are none. Not in the paper (algorithm.hop_bc_anchor
    weighs it): holds the rest of the policy at the rollout's own mean, so that imitating the hop changes the legs
    in the hop and nothing else (README "Choices ... (training)")."""
    free = torch.isnan(ref)
    gap = torch.where(free, mean - old_mean, torch.zeros_like(mean))
    return gap.square().sum() / free.sum().clamp(min=1)


def hop_mix_weight(alg: dict, iteration: int) -> float:
    """Not in the paper: the weight β_mix of the reference-hop action mix (algorithm.hop_mix) at `iteration`:
    hop_mix up to hop_mix_iterations[0], then linearly down to 0 at hop_mix_iterations[1]. The iterations are
    absolute, so a resumed run continues the schedule where it stood."""
    beta0, span = alg["hop_mix"], alg["hop_mix_iterations"]
    if not (isinstance(span, (list, tuple)) and len(span) == 2):
        raise ValueError(f"algorithm.hop_mix_iterations must be [start, end], got {span!r}")
    start, end = span
    if isinstance(beta0, bool) or not isinstance(beta0, (int, float)) or not 0.0 <= beta0 <= 1.0:
        raise ValueError(f"algorithm.hop_mix must be in [0, 1], got {beta0!r}")
    if start > end:
        raise ValueError(f"algorithm.hop_mix_iterations must be [start, end] with start <= end, got {[start, end]}")
    if beta0 == 0.0 or iteration >= end:
        return 0.0
    if iteration <= start:
        return beta0
    return beta0 * (end - iteration) / (end - start)


@torch.no_grad()
def ema_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    """Eq. 8: θ̂ˢ ← τ·θ̂ˢ + (1 − τ)·θˢ (Alg. 1 prints "(1 − τθˢ)"; eq. 8 is the intended form)."""
    for p_hat, p in zip(target.parameters(), online.parameters()):
        p_hat.copy_(tau * p_hat + (1.0 - tau) * p)


# ---------------------------------------------------------------------------------------------------------
# Rollout storage: both groups in one buffer, (T, N, ...) tensors, inputs stored normalized
# ---------------------------------------------------------------------------------------------------------
class Rollout:
    """One iteration of experience for all robots; `is_student` (N,) is the group mask."""

    def __init__(self, agent: Agent, num_steps: int, num_envs: int, num_actions: int, device):
        T, N = num_steps, num_envs
        z = lambda *shape: torch.zeros(*shape, device=device)
        self.obs = z(T, N, agent.num_obs)
        self.hist = z(T, N, agent.history_len, agent.num_obs) if agent.student_encoder is not None else None
        self.priv = z(T, N, agent.num_privileged) if agent.priv_norm is not None else None
        self.next_priv = z(T, N, agent.num_privileged) if agent.world_model is not None else None
        self.wm_valid = z(T, N) if agent.world_model is not None else None   # 0 where the simulation was unstable
        self.actions, self.mean = z(T, N, num_actions), z(T, N, num_actions)
        self.log_prob, self.values, self.rewards, self.dones = z(T, N), z(T, N), z(T, N), z(T, N)
        self.timeout_values = z(T, N)                # V(s_final) at time-out steps, else 0
        self.last_values = z(N)
        self.log_std = z(num_actions)                # std is state independent and fixed during collection
        self.ref_actions = None                      # (T, N, A) reference-hop actions, NaN where none (hop_bc_coef)
        self.terrain_label = np.zeros((T, N), dtype=np.float32)   # for the PC-correlation hook of train.py


class DynaWM:
    """Algorithm 1: collection and update for one Agent. Optimizers: 'ppo' (α_ppo: θᵗ, θ, std),
    'value' (α_ppo: φ), 'wm' (α_wm: θᵗ, ω), 'student' (β: θˢ, ξ), and, not in the paper, 'hop_bc'
    (lr_hop_bc: θᵗ, θ, std; θ, std with hop_bc_actor_only) when algorithm.hop_bc_coef > 0."""

    def __init__(self, agent: Agent, cfg: dict, num_envs: int, device):
        self.agent, self.alg, self.device = agent, cfg["algorithm"], torch.device(device)
        alg = self.alg
        # the student group is the first ceil(N / student_every) robots, one block: the env puts robot i on
        # terrain column i % n_columns, so a block meets every column alike, where "i % student_every == 0"
        # missed every column of another residue (6 stairs lanes, student_every 4: students on lanes 0, 2, 4 only)
        num_students = -(-num_envs // alg["student_every"]) if agent.has_student_group else 0
        self.is_student = torch.arange(num_envs, device=self.device) < num_students
        self.env_teacher = (~self.is_student).nonzero().squeeze(1)
        self.env_student = self.is_student.nonzero().squeeze(1)
        ppo_enc = agent.student_encoder if agent.method == "robust" else agent.teacher_encoder
        self.params = {"ppo": [*ppo_enc.parameters(), *agent.actor.parameters()],
                       "value": list(agent.critic.parameters())}
        lrs = {"ppo": alg["lr_ppo"], "value": alg["lr_ppo"]}
        if agent.world_model is not None:
            self.params["wm"] = [*agent.teacher_encoder.parameters(), *agent.world_model.parameters()]
        if agent.has_student_group:
            self.params["student"] = [*agent.student_encoder.parameters(),
                                      *(agent.predictor.parameters() if agent.momentum else [])]
            lrs["student"] = alg["lr_student"]
        if alg["hop_bc_coef"]:          # not in the paper: reference-hop imitation, the PPO step's networks
            # (hop_bc_actor_only: the actor θ and std alone, so that θᵗ, and with it the critic's input and the
            # students' target zᵗ, stays with the paper's losses)
            self.params["hop_bc"] = list(agent.actor.parameters() if alg["hop_bc_actor_only"] else self.params["ppo"])
            lrs["hop_bc"] = alg["lr_hop_bc"]
        # fused Adam: one kernel per step instead of a loop over tensors (4x faster on CPU for these nets)
        self.optimizers = {k: torch.optim.Adam(p, lr=lrs[k], fused=True) for k, p in self.params.items()
                           if k != "wm"}
        if "wm" in self.params:         # param group 0: θᵗ (its lr follows the KL schedule, see _adapt_lr), 1: ω
            self.optimizers["wm"] = torch.optim.Adam(
                [{"params": list(agent.teacher_encoder.parameters()), "lr": min(alg["lr_wm"], alg["lr_ppo"])},
                 {"params": list(agent.world_model.parameters())}], lr=alg["lr_wm"], fused=True)

    def _to(self, x: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(x, device=self.device)

    @torch.no_grad()
    def _act_mean(self, o_n, s_n, h_n) -> torch.Tensor:
        """Mean actions: teachers actor(E_θᵗ(s), o), students actor(E_θˢ(o_hist).detach(), o)."""
        ag, t, s = self.agent, self.env_teacher, self.env_student
        mean = torch.empty(o_n.shape[0], ag.actor.log_std.numel(), device=self.device)
        mean[t] = ag.actor(ag.policy_latent(s_n[t] if s_n is not None else None,
                                            h_n[t] if h_n is not None else None), o_n[t])
        if s.numel():
            mean[s] = ag.actor(ag.student_encoder(h_n[s]), o_n[s])
        return mean

    @torch.no_grad()
    def collect(self, env, obs: dict, buf: Rollout = None, on_step=None, mix: float = 0.0):
        """Run num_steps control steps of every robot; returns (buffer, next obs dict).

        Normalizer stats are updated with each step's raw o_t and s_t before normalizing (rsl_rl style).
        on_step(obs, reward, done, info) is called after each env.step (episode bookkeeping in train.py).
        mix (not in the paper, hop_mix_weight): where env.hop_ref_actions is defined the robot executes
        (1 - mix)·a_t + mix·a_ref, a part of the environment for PPO: the buffer keeps the policy's own a_t.
        """
        ag, T, N = self.agent, self.alg["num_steps"], env.num_envs
        buf = buf or Rollout(ag, T, N, env.num_actions, self.device)
        if self.alg["hop_bc_coef"] and buf.ref_actions is None:
            buf.ref_actions = torch.full((T, N, env.num_actions), float("nan"), device=self.device)
        log_std = ag.actor.log_std.detach()
        buf.log_std.copy_(log_std)
        buf.timeout_values.zero_()                       # only time-out entries are written below
        for t in range(T):
            o = self._to(obs["obs"])
            ag.obs_norm.update(o)
            o_n, s_n, h_n = ag.obs_norm(o), None, None
            if ag.student_encoder is not None:           # rma has no use for the history
                h_n = ag.obs_norm(self._to(obs["obs_history"]))
            if ag.priv_norm is not None:                 # robust has no privileged input
                s = self._to(obs["privileged"])
                ag.priv_norm.update(s)
                s_n = ag.priv_norm(s)
            mean = self._act_mean(o_n, s_n, h_n)
            action = mean + log_std.exp() * torch.randn_like(mean)
            buf.obs[t], buf.mean[t], buf.actions[t] = o_n, mean, action
            buf.log_prob[t] = gaussian_log_prob(action, mean, log_std)
            buf.values[t] = ag.value(s_n, h_n)
            if buf.hist is not None:
                buf.hist[t] = h_n
            if buf.priv is not None:
                buf.priv[t] = s_n
            buf.terrain_label[t] = env.terrain_label
            ref = self._to(env.hop_ref_actions()).float() if buf.ref_actions is not None or mix else None
            if buf.ref_actions is not None:              # the reference for the state this action is taken in
                buf.ref_actions[t] = ref
            executed = action if not mix else torch.where(torch.isnan(ref), action, (1 - mix) * action + mix * ref)
            obs, reward, done, info = env.step(executed.cpu().numpy())
            buf.rewards[t], buf.dones[t] = self._to(reward), self._to(done).float()
            final = self._to(info["final_privileged"])
            if buf.next_priv is not None:
                buf.next_priv[t] = ag.priv_norm(final)
                buf.wm_valid[t] = self._to(~info["unstable"]).float()
            timeout = self._to(info["time_outs"])
            if timeout.any():                            # bootstrap time-outs with V(final state)
                idx = timeout.nonzero().squeeze(1)
                fin = final[idx]
                fin_hist = None
                if ag.method == "robust":                # final history = shifted history + clean final o
                    fin_hist = torch.cat([h_n[idx, 1:], ag.obs_norm(fin[:, None, :ag.num_obs])], dim=1)
                buf.timeout_values[t, idx] = ag.value(ag.priv_norm(fin) if ag.priv_norm is not None else None,
                                                      fin_hist)
            if on_step is not None:
                on_step(obs, reward, done, info)
        s_n = ag.priv_norm(self._to(obs["privileged"])) if ag.priv_norm is not None else None
        h_n = ag.obs_norm(self._to(obs["obs_history"])) if ag.method == "robust" else None
        buf.last_values.copy_(ag.value(s_n, h_n))
        return buf, obs

    def _step(self, name: str, tag: str, loss: torch.Tensor) -> None:
        """One gradient step of optimizer `name`; stops on a NaN/inf loss before touching any weight."""
        if not torch.isfinite(loss):
            raise NonFiniteLoss(f"{tag} is {loss.item()}")
        opt = self.optimizers[name]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.params[name], self.alg["max_grad_norm"])
        opt.step()

    def _hop_bc_step(self, mb_priv_t, mb_hist, mb_obs_t, mb_ref_t, mb_mean_old_t, logs) -> None:
        """Not in the paper (hop_bc_coef > 0): imitate the reference hop where it is defined, a step of its own
        optimizer at a fixed rate, so that the KL schedule of the PPO step does not brake it; with hop_bc_anchor,
        every other entry is held at the rollout's mean (pre-update). Teacher rows only: the teacher sees the riser
        in its height scan; a student's zˢ does not show the distance to it, and imitating there pulled the actor
        into the crouch everywhere (every robot fell in 0.4 s)."""
        ag, alg = self.agent, self.alg
        mean = ag.actor(ag.policy_latent(mb_priv_t, mb_hist), mb_obs_t)
        L_hop_bc = hop_bc_loss(mean, mb_ref_t)
        L_imitate = L_hop_bc
        if alg["hop_bc_anchor"]:
            L_hop_anchor = hop_anchor_loss(mean, mb_ref_t, mb_mean_old_t)
            L_imitate = L_imitate + alg["hop_bc_anchor"] * L_hop_anchor
            logs["loss_hop_anchor"].append(L_hop_anchor.item())
        self._step("hop_bc", "loss_hop_bc", alg["hop_bc_coef"] * L_imitate)
        logs["loss_hop_bc"].append(L_hop_bc.item())

    def _adapt_lr(self, kl: float) -> None:
        """Adaptive α_ppo on the KL of each minibatch (rsl_rl / CTS); applies to the PPO and value steps.

        The world-model step moves the policy too, through θᵗ: measured here, one epoch of L_pred steps at
        α_wm = 1e-3 alone gave KL ≈ 0.007 (README.md, training choices), so with a fixed α_wm the schedule shrank
        α_ppo to its floor and PPO stopped learning. So the θᵗ group of the 'wm' optimizer runs at
        min(α_wm, α_ppo): the world model never moves the teacher encoder faster than PPO may. ω keeps α_wm.
        """
        target = self.alg["desired_kl"]
        if target is None:
            return
        lr = self.optimizers["ppo"].param_groups[0]["lr"]
        if kl > 2.0 * target:
            lr = max(1e-5, lr / 1.5)
        elif 0.0 < kl < target / 2.0:
            lr = min(1e-2, lr * 1.5)
        for name in ("ppo", "value"):
            for g in self.optimizers[name].param_groups:
                g["lr"] = lr
        if "wm" in self.optimizers:
            self.optimizers["wm"].param_groups[0]["lr"] = min(self.alg["lr_wm"], lr)

    def update(self, buf: Rollout) -> dict:
        """Algorithm 1 lines 6-18 on one rollout; returns {log tag: mean value over the minibatches}."""
        ag, alg = self.agent, self.alg
        logs = defaultdict(list)

        # ---- Alg. 1 line 6: compute R̂_t and Â_t using GAE ----
        b_adv, b_returns = compute_gae(buf.rewards, buf.values, buf.dones, buf.timeout_values,
                                       buf.last_values, alg["gamma"], alg["gae_lambda"])
        T, N = buf.rewards.shape
        flat = lambda x: None if x is None else x.reshape(T * N, *x.shape[2:])
        b_obs, b_hist, b_priv, b_next_priv = flat(buf.obs), flat(buf.hist), flat(buf.priv), flat(buf.next_priv)
        b_actions, b_mean, b_log_prob = flat(buf.actions), flat(buf.mean), flat(buf.log_prob)
        b_ref = flat(buf.ref_actions)
        b_returns, b_adv = flat(b_returns), flat(b_adv)
        b_adv = (b_adv - b_adv.mean()) / (b_adv.std() + 1e-8)        # joint normalization of both groups (CTS)
        # s_{t+1} is final_privileged, the real successor also where the episode ended (fall, time-out);
        # only an unstable simulation has none
        b_wm_valid = None if buf.wm_valid is None else flat(buf.wm_valid) > 0
        b_is_student = self.is_student.repeat(T)                     # group mask, row t*N + i
        b_idx_t, b_idx_s = (~b_is_student).nonzero().squeeze(1), b_is_student.nonzero().squeeze(1)
        b_zs = None
        if b_idx_s.numel():                                          # zˢ for L^{ppo,s}: θˢ is fixed until line 14
            with torch.no_grad():
                b_zs = torch.zeros(T * N, ag.latent_dim, device=self.device)
                b_zs[b_idx_s] = ag.student_encoder(b_hist[b_idx_s])

        # ---- Alg. 1 lines 7-13: for each epoch and minibatch ----
        M = alg["num_minibatches"]
        for epoch in range(alg["num_epochs"]):
            perm_t = b_idx_t[torch.randperm(b_idx_t.numel(), device=self.device)].chunk(M)
            perm_s = b_idx_s[torch.randperm(b_idx_s.numel(), device=self.device)].chunk(M) if b_zs is not None \
                else [b_idx_s] * M
            for mb_t, mb_s in zip(perm_t, perm_s):
                mb, n_t = torch.cat([mb_t, mb_s]), mb_t.numel()      # teacher rows first, then student rows
                mb_obs, mb_actions, mb_adv, mb_log_prob = b_obs[mb], b_actions[mb], b_adv[mb], b_log_prob[mb]
                mb_priv = None if b_priv is None else b_priv[mb]
                mb_hist = b_hist[mb] if ag.method == "robust" else None   # robust acts and values on history

                # lines 8-9: world model and teacher encoder, ϖ = (θᵗ, ω) ← ϖ − α_wm ∇L_pred (eq. 5);
                # the actor-critic is fixed: only θᵗ and ω are in the 'wm' optimizer (θᵗ's rate is
                # min(α_wm, α_ppo), see _adapt_lr).
                if ag.world_model is not None:
                    L_pred = loss_pred(ag, mb_priv, mb_actions, b_next_priv[mb], b_wm_valid[mb])
                    self._step("wm", "loss_pred", L_pred)
                    logs["loss_pred"].append(L_pred.item())

                # lines 10-11: actor and teacher encoder, ϑ = (θᵗ, θ) on L^{ppo,t} + L^{ppo,s} (eq. 2), each
                # group averaged over its own samples; students act on the detached zˢ.
                log_std = ag.actor.log_std
                mb_z = ag.policy_latent(None if mb_priv is None else mb_priv[:n_t], mb_hist)
                if b_zs is not None:
                    mb_z = torch.cat([mb_z, b_zs[mb_s]])
                mb_mean = ag.actor(mb_z, mb_obs)
                lp = gaussian_log_prob(mb_actions, mb_mean, log_std)
                L_ppo_t = ppo_clip_loss(lp[:n_t], mb_log_prob[:n_t], mb_adv[:n_t], alg["clip_eps"])
                L_ppo = L_ppo_t
                if b_zs is not None:
                    L_ppo_s = ppo_clip_loss(lp[n_t:], mb_log_prob[n_t:], mb_adv[n_t:], alg["clip_eps"])
                    L_ppo = L_ppo + L_ppo_s
                    logs["loss_ppo_s"].append(L_ppo_s.item())
                entropy = (log_std + 0.5 * math.log(2 * math.pi * math.e)).sum()
                with torch.no_grad():                                # KL(π_old ‖ π) for the adaptive α_ppo
                    old_std, new_std = buf.log_std.exp(), log_std.exp()
                    kl = (log_std - buf.log_std + (old_std.square() + (b_mean[mb] - mb_mean).square())
                          / (2 * new_std.square()) - 0.5).sum(-1).mean().item()
                self._adapt_lr(kl)
                self._step("ppo", "loss_ppo", L_ppo - alg["entropy_coef"] * entropy)
                logs["loss_ppo_t"].append(L_ppo_t.item())
                logs["entropy"].append(entropy.item())
                logs["approx_kl"].append(kl)

                # line 12: critic φ ← φ − α_ppo ∇L^value (eq. 3), on both groups (see choices)
                L_value = (ag.value(mb_priv, mb_hist) - b_returns[mb]).square().mean()
                self._step("value", "loss_value", L_value)
                logs["loss_value"].append(L_value.item())

                if "hop_bc" in self.optimizers:      # not in the paper: the reference-hop imitation step
                    self._hop_bc_step(None if mb_priv is None else mb_priv[:n_t], mb_hist, mb_obs[:n_t],
                                      b_ref[mb_t], b_mean[mb_t], logs)

        # ---- Alg. 1 lines 14-18: student epochs on D^s ----
        if b_idx_s.numel():
            with torch.no_grad():                                    # zᵗ target, detached (θᵗ is fixed here)
                b_zt_s = ag.teacher_encoder(b_priv[b_idx_s])
            for epoch in range(alg["student_epochs"]):
                perm = torch.randperm(b_idx_s.numel(), device=self.device)
                for mb_pos in perm.chunk(alg["student_minibatches"]):
                    # line 16: θˢ ← θˢ − β ∇(L_moment + λ·L_mse)   (w/o MT: L_mse alone)
                    parts = loss_student(ag, b_hist[b_idx_s[mb_pos]], b_zt_s[mb_pos], alg["lambda_mse"])
                    self._step("student", "loss_student", parts["loss_student"])
                    for k, v in parts.items():
                        logs[k].append(v.item())
                    # line 17: θ̂ˢ ← τθ̂ˢ + (1 − τ)θˢ (eq. 8)
                    if ag.momentum:
                        ema_update(ag.target_encoder, ag.student_encoder, alg["tau"])

        out = {k: float(np.mean(v)) for k, v in logs.items()}
        out["lr_ppo"] = self.optimizers["ppo"].param_groups[0]["lr"]
        if "wm" in self.optimizers:
            out["lr_wm_teacher_encoder"] = self.optimizers["wm"].param_groups[0]["lr"]
        out["action_std"] = ag.actor.log_std.exp().mean().item()
        return out


# ---------------------------------------------------------------------------------------------------------
# Checkpoints (format: README.md, "Training")
# ---------------------------------------------------------------------------------------------------------
def to_saveable(x):
    """numpy arrays -> tensors and numpy scalars -> python, recursively (torch.load(weights_only=True) safe)."""
    if isinstance(x, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(x).copy())
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, dict):
        return {k: to_saveable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return type(x)(to_saveable(v) for v in x)
    return x


def from_saveable(x):
    """Inverse of to_saveable: tensors -> numpy arrays, recursively."""
    if isinstance(x, torch.Tensor):
        return x.numpy()
    if isinstance(x, dict):
        return {k: from_saveable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return type(x)(from_saveable(v) for v in x)
    return x


def robot_sha1() -> str:
    """SHA-1 of robot.xml, so that evaluate.py --compare can tell checkpoints of a changed robot apart."""
    from env import ROBOT_XML
    with open(ROBOT_XML, "rb") as f:
        return hashlib.sha1(f.read()).hexdigest()


def make_checkpoint(cfg: dict, agent: Agent, iteration: int, obs_layout, privileged_layout, num_actions: int,
                    trainer: DynaWM = None, rng: dict = None, env_state: dict = None) -> dict:
    """The checkpoint dict; without trainer/rng/env_state it is slim (networks, normalizers, config)."""
    ckpt = {"format_version": FORMAT_VERSION, "config": cfg, "variant": variant_name(cfg),
            "iteration": int(iteration),
            "obs_layout": [[str(n), int(k)] for n, k in obs_layout],
            "privileged_layout": [[str(n), int(k)] for n, k in privileged_layout],
            "num_actions": int(num_actions),
            "robot_sha1": robot_sha1(),
            "model": {name: {k: v.detach().cpu() for k, v in m.state_dict().items()}
                      for name, m in agent.networks().items()}}
    if trainer is not None:
        ckpt["optimizer"] = {k: o.state_dict() for k, o in trainer.optimizers.items()}
    if rng is not None:
        ckpt["rng"] = rng
    if env_state is not None:
        ckpt["env_state"] = to_saveable(env_state)
    return ckpt


def slim_checkpoint(ckpt: dict) -> dict:
    """A copy for shipping: networks, normalizers, config and layouts, without optimizer, RNG and env state."""
    return {k: v for k, v in ckpt.items() if k not in ("optimizer", "rng", "env_state")}


def save_checkpoint(path: str, ckpt: dict) -> None:
    """Atomic write: a crash leaves either the old file or the new one, never half of one."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.tmp"
    torch.save(ckpt, tmp)
    os.replace(tmp, path)


def read_checkpoint(path: str) -> dict:
    """torch.load(weights_only=True) with one-line errors for a missing file or a file that is no checkpoint."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"checkpoint not found: {path}")
    if not zipfile.is_zipfile(path):                 # torch.save writes a zip archive
        raise ValueError(f"{path} is not a DynaWM checkpoint (not a torch.save zip archive)")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, KeyError, ValueError, OSError) as e:
        raise ValueError(f"{path} is not a DynaWM checkpoint (torch.load failed: {type(e).__name__})") from None
    if not isinstance(ckpt, dict) or "format_version" not in ckpt or "model" not in ckpt:
        raise ValueError(f"{path} is not a DynaWM checkpoint (no format_version/model)")
    if ckpt["format_version"] != FORMAT_VERSION:
        raise ValueError(f"{path}: checkpoint format {ckpt['format_version']} is not supported "
                         f"(this code reads format {FORMAT_VERSION})")
    return ckpt


STUDENT_NETWORKS = ("student_encoder", "target_encoder", "predictor")   # θˢ, θ̂ˢ, ξ: what --new-student re-draws


def load_networks(agent: Agent, ckpt: dict, skip: tuple = ()) -> None:
    """Load ckpt["model"] into agent, with a one-line ValueError when they do not match; networks named in
    `skip` keep their fresh initialization (train.py --new-student)."""
    nets = agent.networks()
    if set(nets) - set(skip) != set(ckpt["model"]) - set(skip):
        raise ValueError(f"checkpoint networks {sorted(ckpt['model'])} do not match its config "
                         f"(variant {agent.method} needs {sorted(nets)})")
    for name, m in nets.items():
        if name in skip:
            continue
        try:
            m.load_state_dict(ckpt["model"][name])
        except RuntimeError as e:
            detail = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
            hint = " (train.py --new-student starts the student afresh)" if name in STUDENT_NETWORKS else ""
            raise ValueError(f"checkpoint network {name!r} does not match its config: {detail[-1]}{hint}") from None


def build_agent(ckpt: dict, device="cpu") -> Agent:
    """The Agent a checkpoint describes, with its weights and normalizer stats loaded."""
    cfg = ckpt["config"]
    num_obs = sum(k for _, k in ckpt["obs_layout"])
    num_priv = sum(k for _, k in ckpt["privileged_layout"])
    agent = Agent(cfg, num_obs, num_priv, cfg["env"]["observation"]["history_len"], ckpt["num_actions"])
    load_networks(agent, ckpt)
    return agent.to(device)


def check_layouts(ckpt: dict, env) -> None:
    """ValueError naming the first difference between the checkpoint's observation layouts and env's."""
    for key in ("obs_layout", "privileged_layout"):
        mine = [[str(n), int(k)] for n, k in getattr(env, key)]
        if mine != ckpt[key]:
            diff = next((f"{a} vs {b}" for a, b in zip(ckpt[key], mine) if a != b), f"{len(ckpt[key])} vs {len(mine)} pieces")
            raise ValueError(f"checkpoint {key} does not match this env ({diff})")
    if ckpt["num_actions"] != env.num_actions:
        raise ValueError(f"checkpoint has {ckpt['num_actions']} actions, this env {env.num_actions}")


def load_checkpoint(path: str, device="cpu") -> tuple:
    """(cfg, agent in eval mode, raw checkpoint dict) from a file written by train.py (contract API)."""
    ckpt = read_checkpoint(path)
    return ckpt["config"], build_agent(ckpt, device).eval(), ckpt


# ---------------------------------------------------------------------------------------------------------
# Benchmark of the learner and the slim-checkpoint tool:  python dynawm.py --bench | --slim IN OUT
# ---------------------------------------------------------------------------------------------------------
def matmul_gflops(n: int = 2048, repeats: int = 10, trials: int = 3) -> float:
    """Plain float32 n×n matmul throughput on this machine, best of `trials` (the learner's reference)."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    best = float("inf")
    for _ in range(trials):
        t0 = time.perf_counter()
        for _ in range(repeats):
            a @ b
        best = min(best, time.perf_counter() - t0)
    return 2 * n ** 3 * repeats / best / 1e9


def bench_update(cfg: dict, num_envs: int, num_obs: int, num_privileged: int, history_len: int,
                 num_actions: int, trials: int = 3) -> dict:
    """Time DynaWM.update on a synthetic rollout of the configured size (no env; best of `trials`, since the
    machine may be shared), count its matmul FLOPs with torch's FlopCounterMode, and time the per-step
    inference that collection adds to the simulation."""
    from torch.utils.flop_counter import FlopCounterMode
    agent = Agent(cfg, num_obs, num_privileged, history_len, num_actions)
    trainer = DynaWM(agent, cfg, num_envs, "cpu")
    T = cfg["algorithm"]["num_steps"]
    buf = Rollout(agent, T, num_envs, num_actions, "cpu")
    for name in ("obs", "hist", "priv", "next_priv", "actions", "mean", "rewards", "values"):
        x = getattr(buf, name)
        if x is not None:
            x.normal_()
    buf.dones.bernoulli_(0.01)
    buf.log_prob.copy_(gaussian_log_prob(buf.actions, buf.mean, buf.log_std))
    trainer.update(buf)                                               # warm-up
    with FlopCounterMode(display=False) as counter:
        trainer.update(buf)
    update_s = float("inf")
    for _ in range(trials):
        t0 = time.perf_counter()
        trainer.update(buf)
        update_s = min(update_s, time.perf_counter() - t0)
    o, s, h = buf.obs[0], buf.priv[0] if buf.priv is not None else None, buf.hist[0] if buf.hist is not None else None
    t0 = time.perf_counter()
    with torch.no_grad():
        for _ in range(T):
            trainer._act_mean(o, s, h)
            agent.value(s, h)
    infer_s = time.perf_counter() - t0
    flops = counter.get_total_flops()
    mm = matmul_gflops()
    return {"variant": variant_name(cfg), "num_envs": num_envs, "samples": T * num_envs,
            "update_s": round(update_s, 3), "inference_s_per_iteration": round(infer_s, 3),
            "update_gflop": round(flops / 1e9, 2), "learner_gflops": round(flops / update_s / 1e9, 1),
            "matmul_gflops": round(mm, 1), "fraction_of_matmul": round(flops / update_s / 1e9 / mm, 3)}


def main(argv=None) -> None:
    """CLI: --bench (learner timing at the configured sizes) or --slim IN OUT (shipping checkpoint)."""
    import argparse
    import json
    from env import load_config
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--bench", action="store_true", help="time one update on a synthetic rollout")
    p.add_argument("--slim", nargs=2, metavar=("IN", "OUT"), help="write a slim copy of checkpoint IN to OUT")
    p.add_argument("--config", default="config.yaml")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    p.add_argument("--num-envs", type=int, default=None)
    p.add_argument("--trials", type=int, default=3, help="timed updates; the best one counts")
    p.add_argument("--dims", type=int, nargs=4, default=[30, 236, 5, 8], metavar=("OBS", "PRIV", "H", "ACT"),
                   help="observation sizes of the synthetic rollout (default: this repo's env)")
    args = p.parse_args(argv)
    if args.slim:
        save_checkpoint(args.slim[1], slim_checkpoint(read_checkpoint(args.slim[0])))
        print(f"wrote {args.slim[1]}")
    elif args.bench:
        cfg = load_config(args.config, args.set)
        n = args.num_envs or cfg["runner"]["num_envs"]
        print(json.dumps(bench_update(cfg, n, *args.dims, trials=args.trials)))
    else:
        p.error("nothing to do: give --bench or --slim IN OUT")


if __name__ == "__main__":
    main()
