"""DynaWM: concurrent teacher-student PPO with a world-model regularizer and a momentum target encoder.

Reads top to bottom as the paper's Algorithm 1 (dynawm.tex §III): `DynaWM.collect` fills one rollout buffer for
both groups (the student group is the first ceil(N / student_every) robots, one block: the paper's 3000/1000 split
at student_every 4); `DynaWM.update` takes the teachers' rows D^t and the students' rows D^s from it, runs GAE
(line 6), the epochs of world-model (eq. 5), PPO (eq. 2) and value (eq. 3) steps (lines 7-13), and the student
epochs of L_moment (eq. 8) + λ·L_mse (eq. 9) with the EMA of eq. 7 (lines 14-18), one method per step.
The baselines (§IV-B) are Agent variants: the networks they have and what PPO's encoder and the critic see;
collect and update take no branch of their own for them.
Not in the paper: the reference-hop action mix, `HopAids` of stair_aids.py, and the action targets L_act of the
student step (algorithm.lambda_action), both idle at the defaults.
Naming: D_t / D_s = one group's rows of the whole rollout (CleanRL's b_), mb_ = one minibatch; θᵗ teacher encoder,
θˢ student encoder, θ̂ˢ momentum target encoder, ω world model, ξ predictor, φ critic, τ EMA decay, λ L_mse weight.
Checkpoint files: checkpoint.py; the learner's benchmark: bench.py update.
Paper contradictions and the choices made: docs/choices.md.
"""
import copy
import math
from collections import defaultdict
from dataclasses import dataclass, fields
from typing import Optional

import numpy as np
import torch
from torch import nn
import torch.nn.functional as F

from networks import Actor, Critic, Encoder, RunningNorm, WorldModel, mlp, student_encoder, WORLD_MODELS
from stair_aids import HopAids, tilted

METHODS = ("dynawm", "cts", "rma", "robust")
NETWORKS = ("obs_norm", "priv_norm", "teacher_encoder", "student_encoder", "target_encoder", "predictor",
            "world_model", "actor", "standup_actor", "critic")
GRAVITY = slice(3, 6)         # o_t's projected gravity (env.obs_layout: ang_vel 3 | projected_gravity 3 | ...)


def tilted_rows(obs: torch.Tensor, tilt: float) -> torch.Tensor:
    """(N,) bool: the rows of raw o_t (..., num_obs) tilted above `tilt` (stair_aids.tilted, the aids' rule): the
    stand-up actor's rows (Agent.standup_gate and the exported policy.pt)."""
    return tilted(obs[..., GRAVITY], tilt)


def switched_mean(actor: nn.Module, standup_actor: Optional[nn.Module], z, obs_n, down) -> torch.Tensor:
    """The actor's mean on (z, o_t normalized), or where `down` (not None) the stand-up actor's on the detached z
    (Agent.mean_action and the exported policy.pt)."""
    mean = actor(z, obs_n)
    if down is None:
        return mean
    return torch.where(down[:, None], standup_actor(z.detach(), obs_n), mean)


def switched_log_std(log_std: torch.Tensor, standup_log_std: Optional[torch.Tensor], down) -> torch.Tensor:
    """The actor's log σ (A,), or with `down` (not None) (N, A): the stand-up actor's on those rows."""
    return log_std if down is None else torch.where(down[:, None], standup_log_std, log_std)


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
    if method in ("rma", "robust") and alg.get("lambda_roa", 0) > 0:
        raise ValueError(f"algorithm.lambda_roa={alg['lambda_roa']}: method {method} has no student to pull the "
                         f"teacher latent toward; expected 0")
    return method, wm, mt


def variant_name(cfg: dict) -> str:
    """Short run name: 'dynawm-res-mt', 'dynawm-off-nomt', 'cts', 'rma', 'robust'."""
    method, wm, mt = resolve_variant(cfg["algorithm"])
    return f"dynawm-{wm}-{'mt' if mt else 'nomt'}" if method == "dynawm" else method


class Agent(nn.Module):
    """Every network of one variant plus the observation normalizers (API used by evaluate.py).

    A variant is the networks it has (None where it lacks one) and what PPO's encoder and the critic see:
    dynawm has them all (w/o WM: no ω; w/o MT: no θ̂ˢ, ξ), cts is dynawm without ω, θ̂ˢ and ξ, rma has no student
    encoder, and robust no privileged input: no teacher encoder, its history encoder is trained by PPO and its critic
    sees the history. Public methods take raw env observations and normalize inside.
    """

    def __init__(self, cfg: dict, num_obs: int, num_privileged: int, history_len: int, num_actions: int):
        super().__init__()
        pol, alg = cfg["policy"], cfg["algorithm"]
        self.method, self.wm_kind, self.momentum = resolve_variant(alg)
        self.num_obs, self.num_privileged, self.history_len = num_obs, num_privileged, history_len
        # not in the paper (a choice, policy.normalize_latent): L2-normalized zᵗ and zˢ, as in CTS re-implementations
        act, lat, unit = pol["activation"], pol["latent_dim"], pol["normalize_latent"]
        self.latent_dim = lat
        self.ppo_on_history = self.method == "robust"        # PPO's encoder and the critic see o_{t:t-H}, not s_t
        self.obs_norm = RunningNorm(num_obs, pol["obs_clip"])
        self.priv_norm = RunningNorm(num_privileged, pol["obs_clip"]) if not self.ppo_on_history else None
        self.teacher_encoder = (Encoder(num_privileged, pol["teacher_encoder"], lat, act, unit)
                                if not self.ppo_on_history else None)                             # E_θᵗ
        self.student_encoder = (student_encoder(pol, num_obs, history_len, lat)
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
        # not in the paper (policy.standup_actor_tilt > 0): a second actor, with a σ of its own, for a robot tilted
        # above the tilt, so that learning to get up does not move the actor that climbs (docs/choices.md#standup-actor)
        self.standup_tilt = pol["standup_actor_tilt"]
        self.standup_actor = (Actor(lat, num_obs, pol["actor"], num_actions, act, pol["init_std"])
                              if self.standup_tilt > 0 else None)
        critic_in = num_obs * history_len if self.ppo_on_history else num_privileged
        self.critic = Critic(critic_in, pol["critic"], act)                                       # φ

    def add_standup_actor(self, tilt: float) -> None:
        """Not in the paper: give a one-actor Agent its stand-up actor (policy.standup_actor_tilt), a copy of the
        actor and its σ, as a schedule's later stage adds it (docs/choices.md#standup-actor); the trainer is built
        after it."""
        self.standup_tilt, self.standup_actor = tilt, copy.deepcopy(self.actor)

    @property
    def has_student_group(self) -> bool:
        """CTS student robots exist (dynawm, cts); rma and robust train a single PPO group."""
        return self.method in ("dynawm", "cts")

    def networks(self) -> dict:
        """{name: module} of every network this variant has (checkpoint keys)."""
        return {n: getattr(self, n) for n in NETWORKS if getattr(self, n) is not None}

    # --- the variant's PPO inputs, already normalized (training code): s_n = s_t, h_n = o_{t:t-H} ---
    @property
    def policy_encoder(self) -> nn.Module:
        """The encoder that PPO trains: E_θᵗ (robust: the proprioceptive history encoder)."""
        return self.student_encoder if self.ppo_on_history else self.teacher_encoder

    def policy_latent(self, s_n: torch.Tensor, h_n: torch.Tensor) -> torch.Tensor:
        """The latent that PPO trains: E_θᵗ(s) (robust: the proprioceptive history encoder)."""
        return self.policy_encoder(h_n if self.ppo_on_history else s_n)

    def value(self, s_n: torch.Tensor, h_n: torch.Tensor) -> torch.Tensor:
        """V_φ on privileged s_t (robust: on the proprioceptive history)."""
        return self.critic(h_n if self.ppo_on_history else s_n)

    def final_value(self, final_privileged: torch.Tensor, h_n: torch.Tensor) -> torch.Tensor:
        """V_φ of final states from the raw s_final (robust: the history h_n shifted by one step, with the clean
        final o, the first num_obs entries of s_final)."""
        if self.ppo_on_history:
            return self.critic(torch.cat([h_n[:, 1:], self.obs_norm(final_privileged[:, None, :self.num_obs])], dim=1))
        return self.critic(self.priv_norm(final_privileged))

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
        return self.mean_action(self.teacher_latent(privileged), self.obs_norm(obs), self.standup_gate(obs))

    def act_student(self, obs_history: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """Deterministic deployed action actor(E_θˢ(o_hist), o) (§IV-D: student encoder + actor)."""
        return self.mean_action(self.student_latent(obs_history), self.obs_norm(obs), self.standup_gate(obs))

    # --- the actor's mean, with the stand-up actor where it is on (not in the paper) ---
    def standup_gate(self, obs: torch.Tensor) -> Optional[torch.Tensor]:
        """(N,) bool: the rows of raw o_t tilted above policy.standup_actor_tilt (tilted_rows), which the stand-up
        actor drives; None without one. Projected gravity is in o_t, so the deployed policy switches alike."""
        if self.standup_actor is None:
            return None
        return tilted_rows(obs, self.standup_tilt)

    def mean_action(self, z: torch.Tensor, obs_n: torch.Tensor, down: Optional[torch.Tensor] = None) -> torch.Tensor:
        """π's mean on (z, o_t normalized): the actor's (the paper); with a stand-up actor, its mean on the rows
        `down` (standup_gate), on the detached z, so that no loss on those rows reaches the encoders or the actor
        that climbs."""
        return switched_mean(self.actor, self.standup_actor, z, obs_n, down)

    def row_log_std(self, down: Optional[torch.Tensor] = None) -> torch.Tensor:
        """log σ of π: the actor's (A,); with a stand-up actor, (N, A) its own on the rows `down`."""
        return switched_log_std(self.actor.log_std, getattr(self.standup_actor, "log_std", None), down)


# ---------------------------------------------------------------------------------------------------------
# Loss pieces (module functions so that tests can check each against the paper's formula)
# ---------------------------------------------------------------------------------------------------------
def gaussian_log_prob(a: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """log π(a) of a diagonal Gaussian, summed over action dims."""
    return (-0.5 * ((a - mean) / log_std.exp()).square() - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)


@torch.no_grad()
def gaussian_kl(old_mean, old_log_std, mean, log_std) -> float:
    """KL(π_old ‖ π) of diagonal Gaussians, summed over action dims and averaged over the rows: the measure of the
    adaptive α_ppo (rsl_rl / CTS, DynaWM._adapt_lr)."""
    old_std, std = old_log_std.exp(), log_std.exp()
    return (log_std - old_log_std + (old_std.square() + (old_mean - mean).square())
            / (2 * std.square()) - 0.5).sum(-1).mean().item()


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
    """Eq. 8: ‖q_ξ(zˢ)/‖q_ξ(zˢ)‖₂ − ẑˢ/‖ẑˢ‖₂‖₂², averaged over the batch (= 2 − 2·cos)."""
    return (F.normalize(p, dim=-1) - F.normalize(z_hat, dim=-1)).square().sum(-1).mean()


def l_mse(z_s: torch.Tensor, z_t: torch.Tensor) -> torch.Tensor:
    """Eq. 9: ‖zˢ − zᵗ‖₂², averaged over the batch (z_t must come detached)."""
    return (z_s - z_t).square().sum(-1).mean()


def loss_pred(agent: Agent, s_n, a, s_next_n, valid) -> torch.Tensor:
    """Eq. 5: L_pred(θᵗ, ω) = E‖W_ω(zᵗ_t, s_t[, a_t]) − s_{t+1}‖², over transitions whose next state is real
    (valid: bool, False where the robot was reset; such rows may hold anything, even NaN, and are dropped).
    Gradients reach θᵗ and ω only."""
    z_t = agent.teacher_encoder(s_n)
    s_hat = agent.world_model(z_t, s_n, a) if agent.wm_sees_action else agent.world_model(z_t, s_n)
    target = torch.where(valid[:, None], s_next_n, s_hat.detach())     # invalid rows: zero error, zero gradient
    return (s_hat - target).square().sum(-1).sum() / valid.sum().clamp(min=1)


def loss_student(agent: Agent, z_s, h_n, z_t, lam: float) -> dict:
    """Alg. 1 line 16: L_s = L_moment + λ·L_mse (with momentum target), or L_mse alone (w/o MT, CTS).

    z_s = E_θˢ(o_{t:t-H}) of the history h_n, with its gradient; z_t is the detached teacher latent. The target
    branch runs under no_grad: only θˢ and ξ get gradients.
    """
    out = {"loss_mse": l_mse(z_s, z_t)}
    if agent.momentum:
        with torch.no_grad():
            z_hat = agent.target_encoder(h_n)                                 # ẑˢ = E_θ̂ˢ(o_{t:t-H})
        out["loss_moment"] = l_moment(agent.predictor(z_s), z_hat)
        out["loss_student"] = out["loss_moment"] + lam * out["loss_mse"]
    else:
        out["loss_student"] = out["loss_mse"]
    return out


def loss_action(agent: Agent, z_s, obs_n, a_t, down=None) -> torch.Tensor:
    """Not in the paper (algorithm.lambda_action): L_act = ‖π(zˢ, o_t) − π(zᵗ, o_t)‖², the actor's mean on the
    student latent against its mean on the teacher latent (a_t, detached) over the students' own rows: the latent
    error weighed by what it changes in the action. Only θˢ steps on it (the student optimizer)."""
    return (agent.mean_action(z_s, obs_n, down) - a_t).square().sum(-1).mean()


def loss_roa(z_t, z_s) -> torch.Tensor:
    """Not in the paper (algorithm.lambda_roa): L_roa = ‖zᵗ − sg(zˢ)‖² over the teachers' rows, zˢ the student's
    estimate from the same rows' histories (regularized online adaptation, Fu et al. 2022): the teacher latent is
    pulled toward what the blind history can tell, so the actor learns to act on a latent the student can reach.
    z_s must come detached; the gradient reaches θᵗ."""
    return l_mse(z_t, z_s)


@torch.no_grad()
def ema_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    """Eq. 7: θ̂ˢ ← τ·θ̂ˢ + (1 − τ)·θˢ (Alg. 1 prints "(1 − τθˢ)"; eq. 7 is the intended form)."""
    for p_hat, p in zip(target.parameters(), online.parameters()):
        p_hat.copy_(tau * p_hat + (1.0 - tau) * p)


# ---------------------------------------------------------------------------------------------------------
# Rollout storage: both groups in one buffer, (T, N, ...) tensors, inputs stored normalized; D^t and D^s are
# its teachers' and its students' rows
# ---------------------------------------------------------------------------------------------------------
def take(x: Optional[torch.Tensor], idx) -> Optional[torch.Tensor]:
    """x[idx], or None where the variant keeps no x."""
    return None if x is None else x[idx]


class Rollout:
    """One iteration of experience for all robots (DynaWM.is_student is the group mask)."""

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
        self.standup_log_std = z(num_actions) if agent.standup_actor is not None else None   # not in the paper
        self.ref_actions = None                      # not in the paper: (T, N, A) reference actions of HopAids
        self.standup_refs = None                     # not in the paper: (T, N, A) the reference stand-up's
        self.std_offset = None                       # not in the paper: (T, N, 1) log σ added while down (HopAids)
        self.down = (torch.zeros(T, N, dtype=torch.bool, device=device)   # not in the paper: the stand-up actor's rows
                     if agent.standup_actor is not None else None)
        self.terrain_label = np.zeros((T, N), dtype=np.float32)   # for the PC-correlation hook of train.py

    def old_log_std(self, down: Optional[torch.Tensor] = None) -> torch.Tensor:
        """π_old's log σ: the actor's (A,); with a stand-up actor, (N, A) its own on the rows `down`."""
        return switched_log_std(self.log_std, self.standup_log_std, down)

    def group(self, robots: torch.Tensor, adv: torch.Tensor, returns: torch.Tensor) -> "Group":
        """The rows of `robots` (indices), flattened time-major to (T·n, ...), with their Â and R̂."""
        rows = lambda x: None if x is None else x[:, robots].flatten(0, 1)
        return Group(obs=rows(self.obs), hist=rows(self.hist), priv=rows(self.priv), next_priv=rows(self.next_priv),
                     wm_valid=None if self.wm_valid is None else rows(self.wm_valid) > 0,
                     actions=rows(self.actions), mean=rows(self.mean), log_prob=rows(self.log_prob),
                     adv=rows(adv), returns=rows(returns), ref_actions=rows(self.ref_actions),
                     standup_refs=rows(self.standup_refs), std_offset=rows(self.std_offset), down=rows(self.down))


@dataclass(eq=False)
class Group:
    """One group's rows of the rollout, (rows, ...) tensors: D^t (the teachers') or D^s (the students', Alg. 1
    line 2). A field is None where the variant keeps no such input; group[idx] holds the rows idx of every field."""
    obs: torch.Tensor = None                   # o_t, normalized
    hist: Optional[torch.Tensor] = None        # o_{t:t-H} (rma: None)
    priv: Optional[torch.Tensor] = None        # s_t (robust: None)
    next_priv: Optional[torch.Tensor] = None   # s_{t+1} (with a world model)
    wm_valid: Optional[torch.Tensor] = None    # bool: s_{t+1} is real (False after an unstable simulation)
    actions: torch.Tensor = None
    mean: torch.Tensor = None                  # π_old's mean
    log_prob: torch.Tensor = None              # log π_old(a_t)
    adv: torch.Tensor = None                   # Â_t, normalized over both groups
    returns: torch.Tensor = None               # R̂_t
    z_s: Optional[torch.Tensor] = None         # D^s: zˢ for L^{ppo,s}, detached
    z_t: Optional[torch.Tensor] = None         # D^s: zᵗ, the target of L_mse, detached
    a_t: Optional[torch.Tensor] = None         # D^s: the actor's means on zᵗ, detached (L_act, logged; not in the paper)
    ref_actions: Optional[torch.Tensor] = None     # not in the paper: HopAids' reference actions
    standup_refs: Optional[torch.Tensor] = None    # not in the paper: the reference stand-up's (standup_ref.py)
    std_offset: Optional[torch.Tensor] = None      # not in the paper: log σ added to the row's (standup_std_scale)
    down: Optional[torch.Tensor] = None            # not in the paper: bool, the stand-up actor's rows (standup_gate)

    def __len__(self) -> int:
        return self.obs.shape[0]

    def __getitem__(self, idx) -> "Group":
        return Group(**{f.name: take(getattr(self, f.name), idx) for f in fields(self)})


def minibatches(M: int, *groups: Group) -> list:
    """M random minibatches of the groups (Alg. 1 lines 7 and 14): the i-th of M pieces of each group's shuffled
    rows, so that every row of every group is in exactly one minibatch (pieces differ by at most one row; a group
    with fewer than M rows sits out some minibatches, and one without any row is left out)."""
    pieces = [[g[i] for i in torch.randperm(len(g), device=g.obs.device).tensor_split(M)] for g in groups]
    return [mb for mb in zip(*pieces) if any(len(g) for g in mb)]


def both(mb_t: Group, mb_s: Group, name: str) -> Optional[torch.Tensor]:
    """Field `name` of a minibatch's teacher rows, then its student rows (one pass of a network over both groups)."""
    x_t, x_s = getattr(mb_t, name), getattr(mb_s, name)
    return None if x_t is None else torch.cat([x_t, x_s])


class LossLog(defaultdict):
    """{log tag: [one value per step]} over an update (rsl_rl style: each loss its own tag)."""

    def __init__(self):
        super().__init__(list)

    def add(self, losses: dict) -> None:
        for tag, value in losses.items():
            self[tag].append(value)

    def means(self) -> dict:
        return {tag: float(np.mean(v)) for tag, v in self.items()}


class DynaWM:
    """Algorithm 1: collection and update for one Agent. Optimizers: 'ppo' (α_ppo: θᵗ, θ, std; robust: its history
    encoder, θ, std), 'value' (α_ppo: φ), 'wm' (α_wm: θᵗ, ω), 'student' (β: θˢ, ξ), and, not in the paper,
    'hop_bc' (HopAids' imitation step, when algorithm.hop_bc_coef > 0)."""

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
        self.params = {"ppo": [*agent.policy_encoder.parameters(), *agent.actor.parameters(),
                               *(agent.standup_actor.parameters() if agent.standup_actor is not None else [])],
                       "value": list(agent.critic.parameters())}
        lrs = {"ppo": alg["lr_ppo"], "value": alg["lr_ppo"]}
        if agent.world_model is not None:
            self.params["wm"] = [*agent.teacher_encoder.parameters(), *agent.world_model.parameters()]
        if agent.has_student_group:
            self.params["student"] = [*agent.student_encoder.parameters(),
                                      *(agent.predictor.parameters() if agent.momentum else [])]
            lrs["student"] = alg["lr_student"]
        self.aids = HopAids(agent, alg, self._step, self.is_student)   # not in the paper; idle at the defaults
        if self.aids.imitates:
            self.params["hop_bc"], lrs["hop_bc"] = self.aids.imitation_params(self.params["ppo"]), alg["lr_hop_bc"]
        # fused Adam: one kernel per step instead of a loop over tensors (4x faster on CPU for these nets)
        self.optimizers = {k: torch.optim.Adam(p, lr=lrs[k], fused=True) for k, p in self.params.items()
                           if k != "wm"}
        if "wm" in self.params:         # param group 0: θᵗ (its lr follows the KL schedule, see _adapt_lr), 1: ω
            self.optimizers["wm"] = torch.optim.Adam(
                [{"params": list(agent.teacher_encoder.parameters()), "lr": min(alg["lr_wm"], alg["lr_ppo"])},
                 {"params": list(agent.world_model.parameters())}], lr=alg["lr_wm"], fused=True)

    def _to(self, x: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(x, device=self.device)

    # ---- collection ----
    def _inputs(self, obs: dict, update_stats: bool) -> tuple:
        """(o_n, s_n, h_n, down): the normalized o_t, s_t and o_{t:t-H} of an env observation dict; None where the
        variant has no network for them (robust: no s_t, rma: no history); down: the stand-up actor's rows of the raw
        o_t (None without one). update_stats first merges the raw o_t and s_t into the normalizer stats (rsl_rl
        style)."""
        ag = self.agent
        o = self._to(obs["obs"])
        if update_stats:
            ag.obs_norm.update(o)
        o_n, s_n, h_n = ag.obs_norm(o), None, None
        if ag.student_encoder is not None:
            h_n = ag.obs_norm(self._to(obs["obs_history"]))
        if ag.priv_norm is not None:
            s = self._to(obs["privileged"])
            if update_stats:
                ag.priv_norm.update(s)
            s_n = ag.priv_norm(s)
        return o_n, s_n, h_n, ag.standup_gate(o)

    @torch.no_grad()
    def _act_mean(self, o_n, s_n, h_n, down=None) -> torch.Tensor:
        """Mean actions: teachers actor(E_θᵗ(s), o), students actor(E_θˢ(o_hist).detach(), o) (the stand-up
        actor's on the rows `down`)."""
        ag, t, s = self.agent, self.env_teacher, self.env_student
        mean = torch.empty(o_n.shape[0], ag.actor.log_std.numel(), device=self.device)
        mean[t] = ag.mean_action(ag.policy_latent(take(s_n, t), take(h_n, t)), o_n[t], take(down, t))
        if s.numel():
            mean[s] = ag.mean_action(ag.student_encoder(h_n[s]), o_n[s], take(down, s))
        return mean

    @torch.no_grad()
    def collect(self, env, obs: dict, buf: Rollout = None, on_step=None, mix: float = 0.0, standup_mix: float = 0.0):
        """Run num_steps control steps of every robot; returns (buffer, next obs dict).

        Normalizer stats are updated with each step's raw o_t and s_t before normalizing (rsl_rl style).
        on_step(obs, reward, done, info) is called after each env.step (episode bookkeeping in train.py).
        mix, standup_mix: not in the paper, the weights of HopAids' action mixes with the reference hop and the
        reference stand-up (hop_mix_weight; 0, the paper, mixes nothing).
        """
        ag, T = self.agent, self.alg["num_steps"]
        buf = buf or Rollout(ag, T, env.num_envs, env.num_actions, self.device)
        buf.log_std.copy_(ag.actor.log_std.detach())
        if buf.standup_log_std is not None:
            buf.standup_log_std.copy_(ag.standup_actor.log_std.detach())
        buf.timeout_values.zero_()                       # only time-out entries are written below
        for t in range(T):
            o_n, s_n, h_n, down = self._inputs(obs, update_stats=True)
            mean = self._act_mean(o_n, s_n, h_n, down)
            log_std = ag.row_log_std(down).detach()
            row_log_std = self.aids.row_log_std(env, buf, t, log_std)     # not in the paper; idle: log_std
            action = mean + row_log_std.exp() * self.aids.exploration_noise(env, mean, t)   # idle: i.i.d. N(0, 1)
            buf.obs[t], buf.mean[t], buf.actions[t] = o_n, mean, action
            buf.log_prob[t] = gaussian_log_prob(action, mean, row_log_std)
            buf.values[t] = ag.value(s_n, h_n)
            if buf.hist is not None:
                buf.hist[t] = h_n
            if buf.priv is not None:
                buf.priv[t] = s_n
            if buf.down is not None:
                buf.down[t] = down
            buf.terrain_label[t] = env.terrain_label
            executed = self.aids.execute(env, buf, t, action, mix, standup_mix)   # not in the paper; idle: `action`
            obs, reward, done, info = env.step(executed.cpu().numpy())
            buf.rewards[t], buf.dones[t] = self._to(reward), self._to(done).float()
            final = self._to(info["final_privileged"])
            if buf.next_priv is not None:
                buf.next_priv[t] = ag.priv_norm(final)
                buf.wm_valid[t] = self._to(~info["unstable"]).float()
            timeout = self._to(info["time_outs"])
            if timeout.any():                            # bootstrap time-outs with V(final state)
                i = timeout.nonzero().squeeze(1)
                buf.timeout_values[t, i] = ag.final_value(final[i], take(h_n, i))
            if on_step is not None:
                on_step(obs, reward, done, info)
        _, s_n, h_n, _ = self._inputs(obs, update_stats=False)
        buf.last_values.copy_(ag.value(s_n, h_n))
        return buf, obs

    # ---- update: Algorithm 1 lines 6-18 ----
    def update(self, buf: Rollout) -> dict:
        """Algorithm 1 lines 6-18 on one rollout; returns {log tag: mean over the update's steps}, rates after it."""
        alg, logs = self.alg, LossLog()
        # lines 2, 6: D^t and D^s, the teachers' and the students' rows, with R̂_t and Â_t from GAE
        D_t, D_s = self.datasets(buf)

        # lines 7-13: for each epoch and minibatch (1/M of D^t beside 1/M of D^s)
        for epoch in range(alg["num_epochs"]):
            for mb_t, mb_s in minibatches(alg["num_minibatches"], D_t, D_s):
                logs.add(self.world_model_step(mb_t, mb_s))        # lines 8-9: ϖ = (θᵗ, ω) on L_pred (eq. 5)
                logs.add(self.ppo_step(mb_t, mb_s, buf))           # lines 10-11: ϑ = (θᵗ, θ) on L^{ppo,t} + L^{ppo,s}
                logs.add(self.value_step(mb_t, mb_s))              # line 12: φ on L^value (eq. 3)
                logs.add(self.aids.imitation_step(mb_t))           # not in the paper (HopAids); idle: nothing

        # lines 14-18: student epochs on D^s (rma and robust have no student group)
        if len(D_s):
            D_s.z_t, D_s.a_t = self.teacher_targets(D_s)           # zᵗ for L_mse (and π(zᵗ)), detached from here
            for epoch in range(alg["student_epochs"]):
                for (mb_s,) in minibatches(alg["student_minibatches"], D_s):
                    logs.add(self.student_step(mb_s))              # line 16: θˢ, ξ on L_moment + λ·L_mse (eqs. 8-9)
                    self.target_step()                             # line 17: θ̂ˢ ← τ·θ̂ˢ + (1 − τ)·θˢ (eq. 7)
        return {**logs.means(), **self.rates()}

    def datasets(self, buf: Rollout) -> tuple:
        """(D^t, D^s): the teachers' and the students' rows of the rollout with R̂_t and Â_t from GAE (line 6; Â
        normalized over both groups together, CTS). D^s also holds zˢ for L^{ppo,s}, detached (θˢ is fixed until
        line 14)."""
        adv, returns = compute_gae(buf.rewards, buf.values, buf.dones, buf.timeout_values, buf.last_values,
                                   self.alg["gamma"], self.alg["gae_lambda"])
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        D_t, D_s = buf.group(self.env_teacher, adv, returns), buf.group(self.env_student, adv, returns)
        with torch.no_grad():
            D_s.z_s = (self.agent.student_encoder(D_s.hist) if len(D_s)
                       else D_s.obs.new_zeros(0, self.agent.latent_dim))
            if self.alg["lambda_roa"] > 0:      # not in the paper: the student's estimate on the teachers' rows
                D_t.z_s = self.agent.student_encoder(D_t.hist)
        return D_t, D_s

    def world_model_step(self, mb_t: Group, mb_s: Group) -> dict:
        """Lines 8-9: ϖ = (θᵗ, ω) ← ϖ − α_wm ∇L_pred (eq. 5), on both groups' transitions. The actor-critic is fixed:
        only θᵗ and ω are in the 'wm' optimizer (θᵗ's rate is min(α_wm, α_ppo), see _adapt_lr). No world model
        (w/o WM, cts, rma, robust): nothing."""
        if self.agent.world_model is None:
            return {}
        mb_priv, mb_actions, mb_next_priv, mb_valid = (both(mb_t, mb_s, name) for name in
                                                       ("priv", "actions", "next_priv", "wm_valid"))
        L_pred = loss_pred(self.agent, mb_priv, mb_actions, mb_next_priv, mb_valid)
        self._step("wm", "loss_pred", L_pred)
        return {"loss_pred": L_pred.item()}

    def ppo_step(self, mb_t: Group, mb_s: Group, buf: Rollout) -> dict:
        """Lines 10-11: ϑ = (θᵗ, θ) ← ϑ − α_ppo ∇(L^{ppo,t} + L^{ppo,s} − entropy bonus) (eq. 2), each group's term
        averaged over its own rows (a group with no rows in this minibatch adds none); students act on the detached
        zˢ. α_ppo first follows this minibatch's KL (_adapt_lr); π_old's σ is the rollout's (`buf`)."""
        ag, alg = self.agent, self.alg
        mb_down = both(mb_t, mb_s, "down")           # not in the paper (the stand-up actor's rows); idle: None
        log_std, old_log_std = ag.row_log_std(mb_down), buf.old_log_std(mb_down)
        mb_z_t = ag.policy_latent(mb_t.priv, mb_t.hist)
        mb_z = torch.cat([mb_z_t, mb_s.z_s])                                       # zᵗ of D^t, zˢ of D^s
        mb_mean = ag.mean_action(mb_z, both(mb_t, mb_s, "obs"), mb_down)
        offset = both(mb_t, mb_s, "std_offset")        # not in the paper (standup_std_scale); idle: None
        row_log_std = log_std if offset is None else log_std + offset
        log_prob = gaussian_log_prob(both(mb_t, mb_s, "actions"), mb_mean, row_log_std).split([len(mb_t), len(mb_s)])
        L_ppo = {tag: ppo_clip_loss(lp, mb.log_prob, mb.adv, alg["clip_eps"])
                 for tag, lp, mb in (("loss_ppo_t", log_prob[0], mb_t), ("loss_ppo_s", log_prob[1], mb_s)) if len(mb)}
        entropy = (ag.actor.log_std + 0.5 * math.log(2 * math.pi * math.e)).sum()
        if ag.standup_actor is not None:             # the stand-up actor's σ, with the same bonus
            entropy = entropy + (ag.standup_actor.log_std + 0.5 * math.log(2 * math.pi * math.e)).sum()
        kl = gaussian_kl(both(mb_t, mb_s, "mean"), old_log_std, mb_mean, log_std)
        self._adapt_lr(kl)
        L_standup, extra = self.aids.standup_term(mb_mean[:len(mb_t)], mb_t)    # not in the paper; idle: 0
        L_roa = 0.0
        if alg["lambda_roa"] > 0 and len(mb_t):   # not in the paper (algorithm.lambda_roa): θᵗ toward sg(zˢ)
            L_roa = loss_roa(mb_z_t, mb_t.z_s)
            extra["loss_roa"] = L_roa.item()
        self._step("ppo", "loss_ppo", sum(L_ppo.values()) - alg["entropy_coef"] * entropy + L_standup
                   + alg["lambda_roa"] * L_roa)
        return {**{tag: L.item() for tag, L in L_ppo.items()}, "entropy": entropy.item(), "approx_kl": kl, **extra}

    def value_step(self, mb_t: Group, mb_s: Group) -> dict:
        """Line 12: φ ← φ − α_ppo ∇L^value (eq. 3), on both groups (docs/choices.md)."""
        mb_value = self.agent.value(both(mb_t, mb_s, "priv"), both(mb_t, mb_s, "hist"))
        L_value = (mb_value - both(mb_t, mb_s, "returns")).square().mean()
        self._step("value", "loss_value", L_value)
        return {"loss_value": L_value.item()}

    @torch.no_grad()
    def teacher_targets(self, D_s: Group) -> tuple:
        """zᵗ = E_θᵗ(s_t) of every student row, the target of L_mse, detached: θᵗ is fixed from line 14 on; and the
        actor's means on it, the teacher's actions (L_act, not in the paper: logged, a loss with lambda_action > 0);
        the actor too is fixed from line 14 on."""
        z_t = self.agent.teacher_encoder(D_s.priv)
        return z_t, self.agent.mean_action(z_t, D_s.obs, D_s.down)

    def student_step(self, mb_s: Group) -> dict:
        """Line 16: θˢ (and ξ) ← − β ∇(L_moment + λ·L_mse) (eqs. 8, 9; w/o MT and cts: L_mse alone), plus
        λ_act·L_act where algorithm.lambda_action > 0 (not in the paper); L_act is logged either way."""
        z_s = self.agent.student_encoder(mb_s.hist)                      # zˢ = E_θˢ(o_{t:t-H})
        losses = loss_student(self.agent, z_s, mb_s.hist, mb_s.z_t, self.alg["lambda_mse"])
        if self.alg["lambda_action"] > 0:   # not in the paper (algorithm.lambda_action): the teacher's actions
            losses["loss_action"] = loss_action(self.agent, z_s, mb_s.obs, mb_s.a_t, mb_s.down)
            losses["loss_student"] = losses["loss_student"] + self.alg["lambda_action"] * losses["loss_action"]
        else:                               # the student-teacher action gap, logged in every run
            with torch.no_grad():
                losses["loss_action"] = loss_action(self.agent, z_s, mb_s.obs, mb_s.a_t, mb_s.down)
        self._step("student", "loss_student", losses["loss_student"])
        return {tag: L.item() for tag, L in losses.items()}

    def target_step(self) -> None:
        """Line 17: θ̂ˢ ← τ·θ̂ˢ + (1 − τ)·θˢ (eq. 7); no momentum target (w/o MT, cts): nothing."""
        if self.agent.target_encoder is not None:
            ema_update(self.agent.target_encoder, self.agent.student_encoder, self.alg["tau"])

    def rates(self) -> dict:
        """The adaptive learning rates and the action std after an update (logged beside the losses)."""
        out = {"lr_ppo": self.optimizers["ppo"].param_groups[0]["lr"]}
        if "wm" in self.optimizers:
            out["lr_wm_teacher_encoder"] = self.optimizers["wm"].param_groups[0]["lr"]
        out["action_std"] = self.agent.actor.log_std.exp().mean().item()
        if self.agent.standup_actor is not None:
            out["standup_action_std"] = self.agent.standup_actor.log_std.exp().mean().item()
        return out

    def _step(self, name: str, tag: str, loss: torch.Tensor) -> None:
        """One gradient step of optimizer `name`; stops on a NaN/inf loss before touching any weight."""
        if not torch.isfinite(loss):
            raise NonFiniteLoss(f"{tag} is {loss.item()}")
        opt = self.optimizers[name]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.params[name], self.alg["max_grad_norm"])
        opt.step()

    def _adapt_lr(self, kl: float) -> None:
        """Adaptive α_ppo on the KL of each minibatch (rsl_rl / CTS); applies to the PPO and value steps.

        The world-model step moves the policy too, through θᵗ: measured here, one epoch of L_pred steps at
        α_wm = 1e-3 alone gave KL ≈ 0.007 (docs/choices.md), so with a fixed α_wm the schedule shrank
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
