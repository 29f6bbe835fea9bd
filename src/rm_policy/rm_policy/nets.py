"""The networks of the agent and their building blocks (the reward network is built from them elsewhere).

Pieces (see ``docs/networks.md`` for the architecture table and the choices made where the paper is silent):

* ``MLPEncoder``: the dense torso of the proprioceptive experts.
* ``Actor`` / ``Critic``: the Gaussian policy head and the value head, shared by every encoder.
* ``RelationalBlock``: the paper's self-attention block (eq. 3).
* ``ResidualBlock``: pre-activation bottleneck 1x1 -> 3x3 -> 1x1 plus skip.
* ``AgentStack``: the Local (``relational=False``) and Non-Local (``relational=True``) perception stacks.
* ``NatureCNN`` and ``LargeImpala``: the two baselines.
The reward network (``Discriminator``) is built from these blocks in ``rm_discriminator.core.reward_net``.

Initialisation (documented, used everywhere): orthogonal weights, zero biases; gain ``sqrt(2)`` for hidden
layers (ReLU / tanh torsos), ``0.01`` for the policy-mean head (the initial policy is near-zero mean, so the
exploration is driven by the log-std), ``1.0`` for the value head and the discriminator logit.

Every pixel network takes ``uint8`` stacked states of shape ``(B, C*k, 84, 84)`` and divides by 255 inside
``forward``: its first convolution is a ``PixelConv2d``, which folds the 1/255 into its weight. Every encoder
exposes ``out_dim`` (its feature width).
"""

from __future__ import annotations

import contextlib
import itertools
import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.modules import module as torch_module

from rm_msgs_py.errors import ConfigError
from rm_policy import cpu_kernels
from rm_policy.config import PRECISIONS

HIDDEN_GAIN = math.sqrt(2.0)
"""Orthogonal-init gain of hidden layers."""
POLICY_GAIN = 0.01
"""Orthogonal-init gain of the policy-mean head."""
VALUE_GAIN = 1.0
"""Orthogonal-init gain of the value head (and of the discriminator logit)."""
LOG_STD_INIT = math.log(0.6)
"""Initial (state-independent) log standard deviation of the Gaussian policy: std 0.6 per action dim."""

ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU}
"""Activations accepted by ``MLPEncoder``."""


@contextlib.contextmanager
def single_thread():
    """Run torch on one intra-op thread inside the block (restored after).

    Measured here: the QR of a tall 1764x256 matrix (the orthogonal init of the agents' FC layer) takes 6 s of
    CPU on 2 threads and 0.02 s on 1 (LAPACK threading pathology), so initialisation runs single-threaded.
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def ortho_init(module: nn.Module, gain: float = HIDDEN_GAIN) -> nn.Module:
    """Orthogonal weights with ``gain`` and zero biases for every Linear/Conv in ``module``; returns it."""
    with single_thread():
        for m in module.modules():
            if isinstance(m, nn.Linear | nn.Conv2d):
                nn.init.orthogonal_(m.weight, gain=gain)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
    return module


class MLPEncoder(nn.Module):
    """Dense torso: ``obs (B, obs_dim) float -> features (B, out_dim)``.

    Each hidden layer is Linear [-> LayerNorm] -> activation, orthogonally initialised with gain sqrt(2).
    """

    def __init__(
        self,
        obs_dim: int,
        hidden: Sequence[int] = (64, 64),
        activation: str = "tanh",
        layer_norm: bool = False,
    ):
        super().__init__()
        if obs_dim < 1:
            raise ConfigError(f"MLPEncoder: obs_dim={obs_dim!r} must be >= 1 (the observation vector length)")
        if activation not in ACTIVATIONS:
            raise ConfigError(
                f"MLPEncoder: activation={activation!r} is not supported; valid choices: {sorted(ACTIVATIONS)}"
            )
        hidden = tuple(int(h) for h in hidden)
        if not hidden or min(hidden) < 1:
            raise ConfigError(
                f"MLPEncoder: hidden={hidden!r} must be a non-empty sequence of positive widths"
            )
        layers: list[nn.Module] = []
        width = obs_dim
        for h in hidden:
            layers.append(nn.Linear(width, h))
            if layer_norm:
                layers.append(nn.LayerNorm(h))
            layers.append(ACTIVATIONS[activation]())
            width = h
        self.net = ortho_init(nn.Sequential(*layers), HIDDEN_GAIN)
        self.obs_dim = obs_dim
        self.out_dim = width

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs.float())


class Actor(nn.Module):
    """Gaussian policy over continuous actions on top of any encoder with an ``out_dim``.

    The mean is a linear head on the encoder's features (orthogonal init, gain 0.01). The log-std is, by
    default, a learned state-independent parameter vector initialised at ``log(0.6)`` (std 0.6 per dim), the
    usual PPO choice for MuJoCo control: exploration noise is decoupled from the features and cannot collapse
    per state. With ``state_dependent_std=True`` a second linear head (gain 0.01, bias ``log_std_init``)
    predicts it instead, clamped to [-5, 2]. Actions are unbounded samples (the simulator clips).
    """

    LOG_STD_MIN = -5.0
    LOG_STD_MAX = 2.0

    def __init__(
        self,
        encoder: nn.Module,
        action_dim: int,
        log_std_init: float = LOG_STD_INIT,
        state_dependent_std: bool = False,
    ):
        super().__init__()
        if action_dim < 1:
            raise ConfigError(f"Actor: action_dim={action_dim!r} must be >= 1 (the number of actuators)")
        if not hasattr(encoder, "out_dim"):
            raise ConfigError(
                f"Actor: encoder {type(encoder).__name__} has no `out_dim` attribute (feature width)"
            )
        self.encoder = encoder
        self.action_dim = action_dim
        self.state_dependent_std = state_dependent_std
        self.mean = ortho_init(nn.Linear(encoder.out_dim, action_dim), POLICY_GAIN)
        if state_dependent_std:
            self.log_std_head = ortho_init(nn.Linear(encoder.out_dim, action_dim), POLICY_GAIN)
            nn.init.constant_(self.log_std_head.bias, log_std_init)
        else:
            self.log_std = nn.Parameter(torch.full((action_dim,), float(log_std_init)))

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``obs -> (mean (B, A), log_std (B, A))`` in float32."""
        feats = self.encoder(obs)
        mean = self.mean(feats).float()
        if self.state_dependent_std:
            log_std = self.log_std_head(feats).float().clamp(self.LOG_STD_MIN, self.LOG_STD_MAX)
        else:
            log_std = self.log_std.expand_as(mean)
        return mean, log_std

    def dist(self, obs: torch.Tensor) -> torch.distributions.Normal:
        mean, log_std = self(obs)
        return torch.distributions.Normal(mean, log_std.exp())

    def log_prob(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Log-density of ``action (B, A)`` summed over action dims: ``(B,)``."""
        return self.dist(obs).log_prob(action.float()).sum(-1)

    def entropy(self, obs: torch.Tensor) -> torch.Tensor:
        """Entropy summed over action dims: ``(B,)``."""
        return self.dist(obs).entropy().sum(-1)

    @torch.no_grad()
    def act(
        self,
        obs: torch.Tensor,
        deterministic: bool = False,
        generator: torch.Generator | None = None,
        noise: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Sample (or take the mean of) the policy: ``(action (B, A), log_prob (B,))``.

        ``generator`` makes the sampling reproducible; it must live on the same device as ``obs``. ``noise``
        ``(B, A)``, standard normal per step, replaces the fresh draw (e.g. ``rm_policy.noise.CorrelatedNoise``).
        """
        mean, log_std = self(obs)
        std = log_std.exp()
        if deterministic:
            action = mean
        else:
            if noise is None:
                noise = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
            elif noise.shape != mean.shape:
                raise ValueError(
                    f"Actor.act: noise of shape {tuple(noise.shape)}, expected {tuple(mean.shape)}"
                )
            action = mean + std * noise.to(mean.dtype)
        return action, gaussian_log_prob(mean, std, action).sum(-1)


def gaussian_log_prob(mean: torch.Tensor, std: torch.Tensor, value: torch.Tensor) -> torch.Tensor:
    """``log N(value; mean, std^2)`` elementwise: the floats ``torch.distributions.Normal(mean, std).log_prob(value)``
    gives, by the same operations, without building the distribution and checking its arguments (about 0.1 ms of a
    batch-1 action here)."""
    var = std**2
    return -((value - mean) ** 2) / (2 * var) - std.log() - math.log(math.sqrt(2 * math.pi))


class Critic(nn.Module):
    """State-value head: ``obs -> V(obs) (B,)``; a linear layer (orthogonal init, gain 1) on the encoder."""

    def __init__(self, encoder: nn.Module):
        super().__init__()
        if not hasattr(encoder, "out_dim"):
            raise ConfigError(
                f"Critic: encoder {type(encoder).__name__} has no `out_dim` attribute (feature width)"
            )
        self.encoder = encoder
        self.value = ortho_init(nn.Linear(encoder.out_dim, 1), VALUE_GAIN)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.value(self.encoder(obs)).float().squeeze(-1)


# ---------------------------------------------------------------------------------------------------------------
# Pixel networks
# ---------------------------------------------------------------------------------------------------------------

FRAME_SIZE = 84
"""Height and width of every frame (pixels)."""
LEAKY_SLOPE = 0.1
"""Leak coefficient of the reward network's leaky ReLUs (paper, reward table)."""


class InputShapeError(ValueError):
    """A tensor given to a pixel network does not have the shape it was built for."""


def check_pixels(x: torch.Tensor, in_channels: int, who: str) -> None:
    """Raise ``InputShapeError`` unless ``x`` is ``(B, in_channels, 84, 84)``."""
    if x.dim() != 4 or x.shape[1] != in_channels or x.shape[2] != FRAME_SIZE or x.shape[3] != FRAME_SIZE:
        raise InputShapeError(
            f"{who}: input of shape {tuple(x.shape)} but expected (B, {in_channels}, {FRAME_SIZE}, {FRAME_SIZE}) "
            f"(B, #colors x k, H, W) with values in [0, 255]; build the network with "
            f"in_channels=#colors x k of the frame stack it is fed"
        )


PIXEL_SCALE = 255.0
"""The networks divide their uint8 input by this inside ``forward`` (DEVELOPERS.md, "Frames")."""


def pixels_as_input(x: torch.Tensor) -> torch.Tensor:
    """uint8 pixels (or float interpolates in [0, 255], for the gradient penalty) as the first layer's operand,
    unscaled: in the autocast dtype where autocast is on (bfloat16 holds every 8-bit value exactly), else float32.
    One pass from uint8, none for a float input."""
    device = x.device.type
    if x.dtype == torch.uint8 and torch.is_autocast_enabled(device):
        return x.to(torch.get_autocast_dtype(device))
    return x.float()


class PixelInput:
    """Makes a convolution the first layer of a pixel network: ``forward(x) = conv(x / 255)`` for pixels ``x`` in
    [0, 255]. The 1/255 is folded into the weight (``conv(x, W / 255)``, the same function), so the pixels are
    converted once and never scaled elementwise. Put it before ``nn.Conv2d`` (or a subclass) in the bases; the
    parameters and their names are the convolution's own."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self._conv_forward(pixels_as_input(x), self.pixel_weight(), self.bias)

    def pixel_weight(self) -> torch.Tensor:
        """The weight applied to the unscaled pixels: ``W / 255``."""
        return self.weight * (1.0 / PIXEL_SCALE)


class PixelConv2d(PixelInput, nn.Conv2d):
    """``nn.Conv2d`` applied to ``x / 255`` of pixels ``x`` in [0, 255] (see :class:`PixelInput`)."""


SN_POWER_ITERATIONS = 2
"""Power iterations per training forward of every spectrally normalised layer. With the usual 1, the estimate
lagged the true norm by up to 4% after 40 Adam steps (lr 3e-4) here; with 2, by 1.4% (tests/test_nets.py)."""


def maybe_sn(
    module: nn.Module, spectral_norm: bool, power_iterations: int = SN_POWER_ITERATIONS
) -> nn.Module:
    """Wrap ``module`` in spectral normalisation (Miyato et al. 2018) if asked."""
    if spectral_norm:
        return nn.utils.parametrizations.spectral_norm(module, n_power_iterations=power_iterations)
    return module


def dry_out_shape(stack: nn.Module, in_channels: int) -> torch.Size:
    """Output shape (without batch) of ``stack`` on one zero 84x84 input: flatten sizes are never typed in."""
    with torch.no_grad():
        return stack(torch.zeros(1, in_channels, FRAME_SIZE, FRAME_SIZE)).shape[1:]


class ChannelSpacePool(nn.Module):
    """MaxPool3D over (channels, height, width): the paper's feature pooling (and spatial pooling).

    ``x (B, C, H, W) -> (B, C', H', W')`` with the 3D kernel sliding over the channel axis too.
    """

    def __init__(
        self, kernel: tuple[int, int, int], stride: tuple[int, int, int], padding: tuple[int, int, int]
    ):
        super().__init__()
        self.kernel, self.stride, self.padding = kernel, stride, padding
        cpu_kernels.library()  # built (or loaded) now rather than in the first forward pass

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # A max over a (channel, height, width) box is a max over the channel window of the spatial maxima, so
        # the 3D pool is two 2D pools: max_pool3d on CPU was 17% of a baseline Algorithm-1 iteration (26 ms per
        # 128x16x42x42 batch); in channels_last the two pools take 7 ms, with bit-identical outputs and the same
        # gradients (tests/test_nets.py).
        kc, kh, kw = self.kernel
        sc, sh, sw = self.stride
        pc, ph, pw = self.padding
        if (kh, kw, sh, sw, ph, pw) != (1, 1, 1, 1, 0, 0):
            if (
                y := cpu_kernels.space_channel_max_pool(x, self.kernel, self.stride, self.padding)
            ) is not None:
                return y  # (B, C', H', W') channels_last: both windows in one pass (the C kernel)
            x = F.max_pool2d(x, (kh, kw), (sh, sw), (ph, pw))  # (B, C, H', W') spatial pool per channel
        b, c, h, w = x.shape
        if (y := cpu_kernels.channel_max_pool(x, kc, sc, pc)) is not None:  # the C kernel
            return y  # (B, C', H', W') channels_last
        if x.is_contiguous(memory_format=torch.channels_last) and c > 1:
            # (B, H', W', C) in memory: pool each pixel's channel vector, no layout copy
            y = F.max_pool1d(x.permute(0, 2, 3, 1).reshape(b * h * w, 1, c), kc, sc, pc)  # (B H' W', 1, C')
            return y.view(b, h, w, -1).permute(0, 3, 1, 2)  # (B, C', H', W') channels_last
        y = F.max_pool2d(
            x.reshape(b, 1, c, h * w), (kc, 1), (sc, 1), (pc, 0)
        )  # (B, 1, C', H'W') channel pool
        return y.view(b, -1, h, w)  # (B, C', H', W')


class ResidualBlock(nn.Module):
    """Pre-activation residual block (He et al. 2016): ``x + conv_n(relu(...conv_1(relu(x))))``.

    Default kernels ``(1, 3, 1)``: the paper's bottleneck ``channels -> inner -> inner -> channels``.
    ``kernel_sizes=(3, 3)`` with ``inner=channels`` is the IMPALA block. Every conv is stride 1 with "same"
    padding ``k // 2``: the paper's table lists padding 0 for the 3x3 conv, which cannot be added to the skip
    connection; "same" padding is what reproduces the paper's parameter and FLOP figures exactly.
    """

    def __init__(self, channels: int, inner: int, kernel_sizes: Sequence[int] = (1, 3, 1)):
        super().__init__()
        self.kernel_sizes = tuple(int(k) for k in kernel_sizes)
        widths = [channels] + [inner] * (len(kernel_sizes) - 1) + [channels]
        layers: list[nn.Module] = []
        for i, k in enumerate(kernel_sizes):
            layers += [nn.ReLU(), nn.Conv2d(widths[i], widths[i + 1], k, stride=1, padding=k // 2)]
        self.body = ortho_init(nn.Sequential(*layers), HIDDEN_GAIN)
        self._bottleneck = tuple(self.body[1::2]) if self.kernel_sizes == (1, 3, 1) else None
        """The bottleneck's three convolutions (a plain tuple: not registered twice), for the C kernel."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self._bottleneck is not None and not _has_hooks(*self.body):
            # the bottleneck's seven operators as one C kernel on CPU (float32, channels_last), None elsewhere
            y = cpu_kernels.residual_block(x, *self._bottleneck)
            if y is not None:
                return y  # (B, C, H, W)
        return x + self.body(x)  # (B, C, H, W)


class RelationalBlock(nn.Module):
    """Self-attention relational block (paper eq. 3): ``u_i -> e(sum_j softmax_j(q(u_i)^T k(u_j)) v(u_j)) + u_i``.

    q, k, v, e are 1x1 convolutions; q, k (and v) have ``channels // 2`` channels, e maps back to ``channels``.
    The softmax is row-wise over all N = H*W positions (no 1/sqrt(d) scaling: the paper has none). No batch
    norm. With ``spectral_norm=True`` (the reward network) all four convs are spectrally normalised.

    ``fused=True`` computes the attention with ``scaled_dot_product_attention`` (a flash-attention kernel: the
    ``(N, N)`` map is never stored), in float32 also under autocast. That kernel's backward is not differentiable,
    so a network whose gradient is differentiated again (the reward network's gradient penalty) uses
    ``fused=False``: the explicit softmax, computed in batch chunks on CPU, with the 1x1 convolutions as matrix
    products (:meth:`by_products`). A forward hook on q, k, v or e makes the block call its layers (:meth:`composed`).
    """

    def __init__(self, channels: int, spectral_norm: bool = False, fused: bool = True):
        super().__init__()
        if channels < 2:
            raise ConfigError(
                f"RelationalBlock: channels={channels} must be >= 2 (q and k use channels // 2)"
            )
        half = channels // 2
        self.channels, self.inner = channels, half
        self.q = maybe_sn(ortho_init(nn.Conv2d(channels, half, 1), 1.0), spectral_norm)
        self.k = maybe_sn(ortho_init(nn.Conv2d(channels, half, 1), 1.0), spectral_norm)
        self.v = maybe_sn(ortho_init(nn.Conv2d(channels, half, 1), 1.0), spectral_norm)
        self.e = maybe_sn(ortho_init(nn.Conv2d(half, channels, 1), 1.0), spectral_norm)
        self.fused = fused
        if fused:
            cpu_kernels.library()  # built (or loaded) now rather than in the first forward pass

    def attention(self, u: torch.Tensor) -> torch.Tensor:
        """Attention map ``(B, N, N)``, row i = softmax over positions j of ``q(u_i)^T k(u_j)``."""
        return _attention_map(_positions(self.q(u)), _positions(self.k(u)))  # (B, N, N)

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        if _has_hooks(self.q, self.k, self.v, self.e):
            return self.composed(u)  # the hooks see their convolutions called
        if self.fused:
            # the projections, the attention and the skip as one C kernel on CPU (float32, channels_last)
            y = cpu_kernels.relational_block(u, self.q, self.k, self.v, self.e)
            if y is not None:
                return y  # (B, C, H, W)
        return self.by_products(u)

    def composed(self, u: torch.Tensor) -> torch.Tensor:
        """The block from its layers: PyTorch's q, k, v, e convolutions around the attention (the attention kernel
        where ``fused``, the explicit softmax otherwise); the same values as :meth:`forward`."""
        b, c, h, w = u.shape  # u: (B, C, H, W)
        mixed = self._mix(_positions(self.q(u)), _positions(self.k(u)), _positions(self.v(u)))  # (B, N, C/2)
        mixed = mixed.reshape(b, h, w, self.inner).permute(0, 3, 1, 2)  # (B, C/2, H, W), channels_last layout
        return self.e(mixed) + u  # (B, C, H, W)

    def by_products(self, u: torch.Tensor) -> torch.Tensor:
        """The block with its 1x1 convolutions as matrix products over the channels of each position: the values
        of :meth:`composed`, on the channels_last layout without a copy. Its gradient of an input gradient takes
        matrix products too, where a 1x1 ``nn.Conv2d``'s is a convolution with a kernel as large as the image."""
        b, c, h, w = u.shape  # u: (B, C, H, W)
        n = h * w
        rows = u.permute(0, 2, 3, 1)  # (B, H, W, C): a view of a channels_last u
        q = _pointwise(self.q, rows).reshape(b, n, self.inner)  # (B, N, C/2)
        k = _pointwise(self.k, rows).reshape(b, n, self.inner)  # (B, N, C/2)
        v = _pointwise(self.v, rows).reshape(b, n, self.inner)  # (B, N, C/2)
        mixed = self._mix(q, k, v)  # (B, N, C/2)
        return _pointwise(self.e, mixed).reshape(b, h, w, c).permute(0, 3, 1, 2) + u  # (B, C, H, W)

    def _mix(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """``sum_j softmax_j(q_i . k_j) v_j`` for ``q, k, v (B, N, C/2)``: the fused kernel where ``fused``, the
        explicit softmax (in batch chunks on CPU) otherwise. ``(B, N, C/2)``."""
        if self.fused:
            return _fused_attention(q, k, v)  # (B, N, C/2)
        b, n = q.shape[0], q.shape[1]
        chunk = b if q.device.type != "cpu" else max(1, ATTENTION_CHUNK_BYTES // (4 * n * n))
        parts = [
            torch.bmm(_attention_map(q[i : i + chunk], k[i : i + chunk]), v[i : i + chunk])  # (b', N, C/2)
            for i in range(0, b, chunk)
        ]
        # mixed[:, i] = sum_j attn[i, j] v_j; attn @ v keeps every (b', N, N) map in its own layout forward and
        # backward (v^T @ attn^T made autograd copy a transposed map per backward)
        return parts[0] if len(parts) == 1 else torch.cat(parts)  # (B, N, C/2)


def _pointwise(conv: nn.Conv2d, rows: torch.Tensor) -> torch.Tensor:
    """A 1x1 convolution ``conv`` of ``rows (..., C_in)``, one row per position: ``(..., C_out)``."""
    weight = conv.weight  # (C_out, C_in, 1, 1), spectrally normalised where conv is
    return F.linear(rows, weight.reshape(weight.shape[0], weight.shape[1]), conv.bias)


def _positions(x: torch.Tensor) -> torch.Tensor:
    """``(B, C, H, W) -> (B, N = H*W, C)``: one row per position (a view for channels_last tensors)."""
    b, c, h, w = x.shape
    return x.permute(0, 2, 3, 1).reshape(b, h * w, c)  # (B, N, C)


ATTENTION_CHUNK_BYTES = 2 * 2**20
"""On CPU, :class:`RelationalBlock` computes its attention in batch chunks whose float32 ``(chunk, N, N)`` maps
take at most this many bytes (about one core's L2 cache here): for the agents' 21x21 maps (N = 441), 2 samples
per chunk. Measured here (2 threads, B = 128, q/k/v of 4 channels): one batched map 198 ms forward + backward,
chunks of 2 77 ms. The values are the same (each sample's attention is independent); on CUDA the batch is one
chunk."""


def _fused_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``softmax_j(q_i . k_j) v_j`` for ``q, k, v (B, N, d)`` by a fused kernel, in float32: ``(B, N, d)``.

    On CPU the small-head C kernel of rm_policy.cpu_kernels, where it could be built; otherwise
    ``scaled_dot_product_attention`` with one head (``unsqueeze(1)``: the 4-D form selects the flash kernel on
    CPU; the 3-D form falls back to the explicit map) and ``scale=1.0`` (the paper's block has no 1/sqrt(d)).
    Autocast is suspended inside: with d = C/2 = 4 the bf16 flash kernel was 2x slower than the float32 one.
    """
    with torch.autocast(q.device.type, enabled=False):
        q, k, v = q.float(), k.float(), v.float()
        out = cpu_kernels.small_head_attention(q, k, v)  # the C kernel, on CPU
        if out is not None:
            return out  # (B, N, d)
        out = F.scaled_dot_product_attention(q.unsqueeze(1), k.unsqueeze(1), v.unsqueeze(1), scale=1.0)
    return out.squeeze(1)  # (B, N, d)


def _attention_map(q: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
    """``softmax_j(q_i . k_j)`` for ``q, k (B, N, d)``: ``(B, N, N)``, rows sum to 1."""
    return torch.softmax(torch.bmm(q, k.transpose(1, 2)), dim=-1)  # (B, N, N): logits[b, i, j] = q_i . k_j


class PixelEncoder(nn.Module):
    """Common frame of the pixel encoders: ``convs`` (ending in Flatten), then FC + LayerNorm + ReLU.

    Subclasses build ``self.convs``, starting with a :class:`PixelConv2d` (which takes the [0, 255] pixels), and
    call ``_add_dense_head``; the flatten size comes from a dry forward pass.
    """

    def __init__(self, in_channels: int):
        super().__init__()
        if in_channels < 1:
            raise ConfigError(f"{type(self).__name__}: in_channels={in_channels} must be >= 1 (#colors x k)")
        self.in_channels = in_channels

    def _add_dense_head(self, features: int) -> None:
        flat = dry_out_shape(self.convs, self.in_channels).numel()
        self.fc = nn.Sequential(ortho_init(nn.Linear(flat, features)), nn.LayerNorm(features), nn.ReLU())
        self.flat_dim, self.out_dim = flat, features

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        check_pixels(x, self.in_channels, type(self).__name__)
        return self.fc(self.convs(x))  # (B, features); convs[0] is a PixelConv2d: it divides by 255


class AgentStack(PixelEncoder):
    """The paper's Local (``relational=False``) / Non-Local (``relational=True``) agent perception stack.

    ``(B, C*k, 84, 84) uint8 -> (B, 256)``:
    x/255 -> Conv 7x7 s2 p3 (``conv_channels``) + ReLU -> MaxPool3D 3x3x3 s2 p1 (channels halve, 42 -> 21) ->
    Residual(inner ``inner1``) -> [Relational] -> Residual + ReLU -> MaxPool3D (3,1,1) s(2,1,1) p(1,0,0)
    (channels halve) [each ReLU is computed after its pool: the same function, cheaper] -> Residual(inner ``inner2``) -> Residual + ReLU -> FC ``features`` + LayerNorm + ReLU.
    The default widths (16 / 4 / 8) reproduce the paper's parameter and FLOP figures (docs/networks.md, Architecture table).
    """

    def __init__(
        self,
        in_channels: int,
        relational: bool,
        conv_channels: int = 16,
        inner1: int = 4,
        inner2: int = 8,
        features: int = 256,
    ):
        super().__init__(in_channels)
        self.relational = relational
        c1 = (conv_channels + 2 - 3) // 2 + 1  # channels after the first MaxPool3D
        c2 = (c1 + 2 - 3) // 2 + 1  # channels after the second MaxPool3D
        # max-pooling and ReLU commute (both are monotone), so each ReLU runs after its pool, on 8x (then 2x)
        # fewer elements: the same values and gradients as the paper's conv -> ReLU -> pool order
        layers: list[nn.Module] = [
            ortho_init(PixelConv2d(in_channels, conv_channels, 7, stride=2, padding=3)),
            ChannelSpacePool((3, 3, 3), (2, 2, 2), (1, 1, 1)),
            nn.ReLU(),
            ResidualBlock(c1, inner1),
        ]
        if relational:
            layers.append(RelationalBlock(c1))
        layers += [
            ResidualBlock(c1, inner1),
            ChannelSpacePool((3, 1, 1), (2, 1, 1), (1, 0, 0)),
            nn.ReLU(),
            ResidualBlock(c2, inner2),
            ResidualBlock(c2, inner2),
            nn.ReLU(),
            nn.Flatten(),
        ]
        self.convs = nn.Sequential(*layers)
        self._add_dense_head(features)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        check_pixels(x, self.in_channels, type(self).__name__)
        stem, pool = self.convs[0], self.convs[1]
        # the 7x7 convolution and the first pool as one node on CPU: its backward takes the convolution's weight
        # gradient straight from the pool's winners (cpu_kernels.conv_space_channel_max_pool); modules with hooks
        # are called as modules
        h = None
        if not _has_hooks(stem, pool):
            h = cpu_kernels.conv_space_channel_max_pool(
                x, stem, stem.pixel_weight(), (pool.kernel, pool.stride, pool.padding)
            )
        if h is None:
            return self.fc(self.convs(x))
        for layer in itertools.islice(self.convs, 2, None):
            h = layer(h)
        return self.fc(h)  # (B, features)


def _has_hooks(*modules: nn.Module) -> bool:
    """Whether a forward hook (global, or on any of ``modules``) would see these modules called."""
    if torch_module._global_forward_hooks or torch_module._global_forward_pre_hooks:
        return True
    return any(m._forward_hooks or m._forward_pre_hooks for m in modules)


class NatureCNN(PixelEncoder):
    """Nature DQN torso (Mnih et al. 2015): 32 8x8 s4, 64 4x4 s2, 64 3x3 s1 (ReLU), FC 512 + LayerNorm + ReLU."""

    def __init__(self, in_channels: int, features: int = 512):
        super().__init__(in_channels)
        self.convs = ortho_init(
            nn.Sequential(
                PixelConv2d(in_channels, 32, 8, stride=4),
                nn.ReLU(),
                nn.Conv2d(32, 64, 4, stride=2),
                nn.ReLU(),
                nn.Conv2d(64, 64, 3, stride=1),
                nn.ReLU(),
                nn.Flatten(),
            )
        )
        self._add_dense_head(features)


class LargeImpala(PixelEncoder):
    """Large IMPALA torso (Espeholt et al. 2018) as in the first author's code (lionelblonde/ppo-gail-pytorch).

    Three stacks of [Conv 3x3 s1 no padding -> MaxPool 3 s2 no padding -> 2 x pre-activation residual block
    (two 3x3 "same" convs)] with 16 / 32 / 32 channels, then ReLU, FC 256 + LayerNorm + ReLU. 15 conv layers.
    """

    def __init__(self, in_channels: int, channels: Sequence[int] = (16, 32, 32), features: int = 256):
        super().__init__(in_channels)
        layers: list[nn.Module] = []
        width = in_channels
        for i, c in enumerate(channels):
            conv = PixelConv2d if i == 0 else nn.Conv2d
            layers += [
                ortho_init(conv(width, c, 3, stride=1, padding=0)),
                nn.MaxPool2d(3, stride=2, padding=0),
                ResidualBlock(c, c, kernel_sizes=(3, 3)),
                ResidualBlock(c, c, kernel_sizes=(3, 3)),
            ]
            width = c
        layers += [nn.ReLU(), nn.Flatten()]
        self.convs = nn.Sequential(*layers)
        self._add_dense_head(features)


# ---------------------------------------------------------------------------------------------------------------
# CPU speed helpers (measured in bench/nets.py; docs/networks.md (CPU speed) says what is default and why)
# ---------------------------------------------------------------------------------------------------------------


def configure_speed(module: nn.Module, channels_last: bool = False) -> nn.Module:
    """Put ``module`` in channels_last memory format if asked (helps the 3x3-conv stacks); returns it."""
    if channels_last:
        module.to(memory_format=torch.channels_last)
    return module


def native_bf16(device: torch.device | str) -> bool:
    """Whether ``device`` computes bfloat16 natively: a CPU with AMX or AVX512-BF16, or a CUDA GPU with bf16."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    if device.type == "cpu":
        return bool(torch.cpu._is_amx_tile_supported() or torch.cpu._is_avx512_bf16_supported())
    return False


def resolve_precision(precision: str, device: torch.device | str) -> bool:
    """``precision`` (one of :data:`PRECISIONS`) on ``device`` -> whether to autocast to bfloat16."""
    if precision not in PRECISIONS:
        raise ConfigError(f"invalid precision {precision!r}: expected one of {', '.join(PRECISIONS)}")
    return precision == "bf16" or (precision == "auto" and native_bf16(device))


def autocast_context(device: torch.device | str, enabled: bool, dtype: torch.dtype = torch.bfloat16):
    """``torch.autocast(device.type, dtype)`` when ``enabled``, else a no-op context.

    Heads and the discriminator logit return float32 either way.
    """
    device_type = torch.device(device).type
    if not enabled:
        return contextlib.nullcontext()
    return torch.autocast(device_type=device_type, dtype=dtype)
