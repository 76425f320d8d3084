"""Networks of DynaWM (paper §II-A, §III-A/B): encoders, actor, critic, world models, predictor, normalizers.

Symbols follow the paper: teacher encoder E_θᵗ (s_t -> zᵗ_t), student encoder E_θˢ (o_{t:t-H} -> zˢ_t),
momentum target encoder E_θ̂ˢ (a copy of E_θˢ, never trained by gradients), predictor q_ξ,
world model W_ω (eq. 4). Every size comes from the `policy:` section of config.yaml.
"""
import math

import torch
from torch import nn
import torch.nn.functional as F

ACTIVATIONS = {"elu": nn.ELU, "relu": nn.ReLU, "tanh": nn.Tanh, "silu": nn.SiLU}
WORLD_MODELS = ("res", "resnet", "mlp", "off")


def activation(name: str) -> nn.Module:
    """A fresh activation module by config name (policy.activation)."""
    if name not in ACTIVATIONS:
        raise ValueError(f"policy.activation: unknown activation {name!r}, expected one of {sorted(ACTIVATIONS)}")
    return ACTIVATIONS[name]()


def mlp(in_dim: int, hidden: list, out_dim: int, act: str) -> nn.Sequential:
    """Dense layers in_dim -> hidden... -> out_dim with `act` between them and none after the last."""
    layers, d = [], in_dim
    for h in hidden:
        layers += [nn.Linear(d, h), activation(act)]
        d = h
    layers.append(nn.Linear(d, out_dim))
    return nn.Sequential(*layers)


class RunningNorm(nn.Module):
    """Running mean/std observation normalizer (stats in float64 buffers, so they live in the checkpoint).

    update() merges a batch into the stats (Chan et al. parallel variance); forward() normalizes and clips.
    The stats only change through update(), which the trainer calls during collection.
    """

    def __init__(self, dim: int, clip: float, eps: float = 1e-8):
        super().__init__()
        self.clip, self.eps = clip, eps
        self.register_buffer("mean", torch.zeros(dim, dtype=torch.float64))
        self.register_buffer("var", torch.ones(dim, dtype=torch.float64))
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        """Merge the rows of x (..., dim) into the running mean and variance."""
        x = x.reshape(-1, self.mean.numel()).to(torch.float64)
        n = x.shape[0]
        if n == 0:
            return
        b_mean, b_var = x.mean(0), x.var(0, unbiased=False)
        total = self.count + n
        delta = b_mean - self.mean
        self.mean += delta * (n / total)
        self.var.copy_((self.var * self.count + b_var * n + delta.square() * (self.count * n / total)) / total)
        self.count.copy_(total)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        std = torch.sqrt(self.var + self.eps).to(x.dtype)
        return ((x - self.mean.to(x.dtype)) / std).clamp(-self.clip, self.clip)


class Encoder(nn.Module):
    """E_θ: an MLP to a latent z; optionally L2-normalized (not in the paper, a choice: policy.normalize_latent, as
    the CTS re-implementations normalize both latents).

    Accepts (N, D) or (N, H, D) input; a history is flattened oldest-first, as the env delivers it.
    """

    def __init__(self, in_dim: int, hidden: list, latent_dim: int, act: str, normalize: bool):
        super().__init__()
        self.net = mlp(in_dim, hidden, latent_dim, act)
        self.normalize = normalize

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        z = self.net(x.flatten(1))
        return F.normalize(z, dim=-1) if self.normalize else z


class TemporalEncoder(nn.Module):
    """E_θˢ over a long history (policy.student_encoder_type: tcn; not in the paper, which gives no encoder): each
    step's o_t through a Dense embedding, then 1-D convolutions over time, flattened, then Dense to the latent
    (RMA's adaptation module: a 32-d embedding, kernel / stride 8 / 4, 5 / 1, 5 / 1 over 50 steps); optionally
    L2-normalized as Encoder. Input (N, H, D), oldest first."""

    def __init__(self, num_obs: int, history_len: int, embed: int, layers: list, latent_dim: int, act: str,
                 normalize: bool):
        super().__init__()
        self.embed = nn.Sequential(nn.Linear(num_obs, embed), activation(act))
        convs, channels, length = [], embed, history_len
        for ch, kernel, stride in layers:
            length = (length - kernel) // stride + 1
            if length < 1:
                raise ValueError(f"policy.tcn.layers={layers}: env.observation.history_len={history_len} is too "
                                 "short for these kernels and strides")
            convs += [nn.Conv1d(channels, ch, kernel, stride), activation(act)]
            channels = ch
        self.convs = nn.Sequential(*convs)
        self.head = nn.Linear(channels * length, latent_dim)
        self.normalize = normalize

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.embed(x).transpose(1, 2)                     # (N, embed, H): time is the convolution's axis
        z = self.head(self.convs(h).flatten(1))
        return F.normalize(z, dim=-1) if self.normalize else z


def student_encoder(pol: dict, num_obs: int, history_len: int, latent_dim: int) -> nn.Module:
    """E_θˢ of policy.student_encoder_type: 'mlp' (Encoder on the flattened history) or 'tcn' (TemporalEncoder)."""
    kind, act, unit = pol["student_encoder_type"], pol["activation"], pol["normalize_latent"]
    if kind == "mlp":
        return Encoder(num_obs * history_len, pol["student_encoder"], latent_dim, act, unit)
    if kind == "tcn":
        return TemporalEncoder(num_obs, history_len, pol["tcn"]["embed"], pol["tcn"]["layers"], latent_dim, act, unit)
    raise ValueError(f"policy.student_encoder_type={kind!r}: expected mlp or tcn")


class Actor(nn.Module):
    """π_θ(a | z, o_t): Gaussian with a state-independent learned std (CTS/rsl_rl style)."""

    def __init__(self, latent_dim: int, num_obs: int, hidden: list, num_actions: int, act: str, init_std: float):
        super().__init__()
        self.net = mlp(latent_dim + num_obs, hidden, num_actions, act)
        # Not in the paper (a choice): a last layer scaled by 0.01, so that the first actions stay near the default
        # pose instead of saturating the clip.
        with torch.no_grad():
            self.net[-1].weight.mul_(0.01)
            self.net[-1].bias.zero_()
        self.log_std = nn.Parameter(torch.full((num_actions,), math.log(init_std)))

    def forward(self, z: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """Mean action."""
        return self.net(torch.cat([z, obs], dim=-1))


class Critic(nn.Module):
    """V_φ(x): the value of a (privileged) input vector (asymmetric actor-critic, §II-A)."""

    def __init__(self, in_dim: int, hidden: list, act: str):
        super().__init__()
        self.net = mlp(in_dim, hidden, 1, act)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x.flatten(1)).squeeze(-1)


class DenseLNSwishBlock(nn.Module):
    """Eq. 6: h_{i+1} = h_i + F_i(h_i), with F_i four successive Dense-LayerNorm-Swish units (§III-A 2)."""

    def __init__(self, width: int):
        super().__init__()
        units = []
        for _ in range(4):
            units += [nn.Linear(width, width), nn.LayerNorm(width), nn.SiLU()]
        self.f = nn.Sequential(*units)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return h + self.f(h)


class PlainResBlock(nn.Module):
    """Res-WM ablation (§IV-B): a standard residual block (He et al.), h_{i+1} = ReLU(h_i + G_i(h_i)),
    G_i four Dense layers with ReLU between them -- the same depth as eq. 6, without LayerNorm and Swish."""

    def __init__(self, width: int):
        super().__init__()
        self.g = mlp(width, [width] * 3, width, "relu")

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return F.relu(h + self.g(h))


class WorldModel(nn.Module):
    """W_ω (eq. 4): predicts s_{t+1} from [zᵗ_t, s_t] (and a_t if configured, see docs/choices.md).

    kind "res" / "resnet": input Dense -> num_blocks residual blocks -> output Dense;
    kind "mlp": the shallow 4-layer MLP of the MLP-WM ablation.
    """

    def __init__(self, kind: str, in_dim: int, out_dim: int, width: int, num_blocks: int):
        super().__init__()
        if kind == "mlp":
            self.net = mlp(in_dim, [width] * 3, out_dim, "elu")
        elif kind in ("res", "resnet"):
            block = DenseLNSwishBlock if kind == "res" else PlainResBlock
            self.net = nn.Sequential(nn.Linear(in_dim, width), *[block(width) for _ in range(num_blocks)],
                                     nn.Linear(width, out_dim))
        else:
            raise ValueError(f"algorithm.world_model: unknown world model {kind!r}, expected one of {WORLD_MODELS}")
        self.kind = kind

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat(inputs, dim=-1))
