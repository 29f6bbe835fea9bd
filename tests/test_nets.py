"""rm_policy.nets / variants, the reward network, the architecture table: shapes, attention, equivariance, gradients, spectral norm, table."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import pytest
import torch
from torch import nn
from torch.nn.utils import parametrize

from rm_discriminator.core.reward_net import Discriminator, build_discriminator
from rm_discriminator.experiments import arch_table
from rm_msgs_py.errors import ConfigError
from rm_policy.nets import (
    Actor,
    AgentStack,
    ChannelSpacePool,
    Critic,
    InputShapeError,
    LargeImpala,
    MLPEncoder,
    NatureCNN,
    PixelConv2d,
    RelationalBlock,
    ResidualBlock,
    autocast_context,
    gaussian_log_prob,
)
from rm_policy.variants import (
    ARCHS,
    VARIANTS,
    build_actor,
    build_critic,
    build_encoder,
    get_variant,
)


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """One intra-op thread per test process (pytest -n 2 on 2 cores): two OpenMP threads per worker on a
    loaded machine make small ops (spectral norm's power iteration, QR) up to 60x slower here."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


ONE_THREAD_ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def pixels(batch: int, channels: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (batch, channels, 84, 84), generator=g, dtype=torch.uint8)


# ----------------------------------------------------------------------------------------------- pixels


@pytest.mark.parametrize("conv_cls", [PixelConv2d, "reward"])
def test_pixel_conv_is_the_convolution_of_pixels_over_255(conv_cls) -> None:
    """The first layer folds 1/255 into its weight: conv(x, W/255) == conv(x/255, W) for uint8 pixels and for the
    gradient penalty's float interpolates (values, weight gradients, input gradients)."""
    from rm_discriminator.core.reward_net import PixelTwiceDifferentiableConv2d

    torch.manual_seed(0)
    cls = PixelTwiceDifferentiableConv2d if conv_cls == "reward" else conv_cls
    conv = cls(4, 16, 7, stride=2, padding=3)
    x = pixels(3, 4)
    interp = (x.float() + torch.rand(x.shape)).requires_grad_(True)  # in [0, 256)
    for inp in (x, interp):
        out = conv(inp)
        ref = nn.Conv2d.forward(conv, inp.float() / 255.0)
        torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-6)
        grads = torch.autograd.grad(out.square().sum(), [conv.weight, conv.bias] + [inp] * inp.requires_grad)
        ref_grads = torch.autograd.grad(
            ref.square().sum(), [conv.weight, conv.bias] + [inp] * inp.requires_grad
        )
        for g, r in zip(grads, ref_grads, strict=True):
            torch.testing.assert_close(g, r, rtol=1e-4, atol=1e-6)
    with autocast_context("cpu", True):  # bf16: the pixels enter exactly (8-bit integers), the weight rounds
        out = conv(x)
        assert out.dtype == torch.bfloat16
    ref = nn.Conv2d.forward(conv, x.float() / 255.0)
    torch.testing.assert_close(out.float(), ref, rtol=0.05, atol=0.02)


# ----------------------------------------------------------------------------------------------- shapes


@pytest.mark.parametrize("colors", [1, 3])
@pytest.mark.parametrize("k", [1, 4, 8])
def test_output_shapes_for_every_network(k: int, colors: int) -> None:
    torch.manual_seed(0)
    c = colors * k
    x = pixels(2, c)
    for arch in ARCHS:
        actor = build_actor(arch, c, action_dim=6)
        mean, log_std = actor(x)
        assert mean.shape == (2, 6) and log_std.shape == (2, 6), arch
        assert mean.dtype == torch.float32
        assert actor.log_prob(x, torch.zeros(2, 6)).shape == (2,)
        assert actor.entropy(x).shape == (2,)
        action, logp = actor.act(x)
        assert action.shape == (2, 6) and logp.shape == (2,)
        assert build_critic(arch, c)(x).shape == (2,), arch
    for relational in (True, False):
        logits = Discriminator(c, relational=relational)(x)
        assert logits.shape == (2,) and logits.dtype == torch.float32


def test_encoder_feature_widths_and_stack_shapes() -> None:
    # the paper's Local agent: 16 ch at 42x42, 8 ch at 21x21 after spatial+feature pooling, 4 ch after the 2nd
    stack = AgentStack(4, relational=True)
    assert stack.flat_dim == 4 * 21 * 21 and stack.out_dim == 256
    shapes = []
    h = stack.convs[0].register_forward_hook(lambda m, i, o: shapes.append(tuple(o.shape)))
    stack(pixels(1, 4))
    h.remove()
    assert shapes == [(1, 16, 42, 42)]
    assert NatureCNN(4).out_dim == 512 and NatureCNN(4).flat_dim == 64 * 7 * 7
    assert LargeImpala(4).flat_dim == 32 * 7 * 7
    assert Discriminator(4).flat_dim == 128 * 2 * 2


def test_uint8_and_float_inputs_agree() -> None:
    torch.manual_seed(0)
    x = pixels(3, 4)
    for net in (AgentStack(4, True), NatureCNN(4), LargeImpala(4), Discriminator(4).eval()):
        torch.testing.assert_close(net(x), net(x.float()))


def test_wrong_input_shape_is_a_clear_error() -> None:
    net = AgentStack(4, relational=False)
    with pytest.raises(InputShapeError) as e:
        net(pixels(2, 3))
    msg = str(e.value)
    assert "(2, 3, 84, 84)" in msg and "(B, 4, 84, 84)" in msg and "in_channels" in msg
    with pytest.raises(InputShapeError, match=r"Discriminator: input of shape \(84, 84\)"):
        Discriminator(1)(torch.zeros(84, 84))


# ------------------------------------------------------------------------------------- relational block


def test_attention_rows_sum_to_one() -> None:
    torch.manual_seed(0)
    block = RelationalBlock(8)
    u = torch.randn(3, 8, 5, 7)
    attn = block.attention(u)
    assert attn.shape == (3, 35, 35)
    assert (attn >= 0).all()
    torch.testing.assert_close(attn.sum(-1), torch.ones(3, 35))
    # and it is not trivially uniform
    assert attn.std() > 1e-3


def test_relational_block_matches_equation_3() -> None:
    torch.manual_seed(1)
    block = RelationalBlock(6)
    u = torch.randn(2, 6, 3, 4)
    flat = u.flatten(2)  # (B, C, N)

    def emb(conv: nn.Conv2d, x: torch.Tensor) -> torch.Tensor:  # position-wise linear map W x + b
        return torch.einsum("oc,bcn->bon", conv.weight[:, :, 0, 0], x) + conv.bias[None, :, None]

    q, k, v = emb(block.q, flat), emb(block.k, flat), emb(block.v, flat)
    assert q.shape == (2, 3, 12) and k.shape == (2, 3, 12)  # half the channels
    out = torch.empty_like(flat)
    for b in range(2):
        for i in range(12):
            w = torch.softmax(torch.stack([q[b, :, i] @ k[b, :, j] for j in range(12)]), 0)
            mixed = sum(w[j] * v[b, :, j] for j in range(12))
            out[b, :, i] = emb(block.e, mixed[None, :, None])[0, :, 0] + flat[b, :, i]
    torch.testing.assert_close(block(u), out.view_as(u), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("channels_last", [False, True])
def test_the_explicit_block_by_matrix_products_equals_its_layers_to_the_second_derivative(
    channels_last,
) -> None:
    """The reward network's block (fused=False) computes its 1x1 convolutions as matrix products over the
    positions' channels: the values, the input gradient and the gradient penalty's gradient of that input gradient
    are those of the block's own convolution layers (``composed``)."""
    torch.manual_seed(3)
    block = RelationalBlock(8, spectral_norm=True, fused=False).double().eval()  # the same weights for both
    u = torch.randn(2, 8, 5, 6, dtype=torch.float64)
    if channels_last:
        u = u.contiguous(memory_format=torch.channels_last)
    u.requires_grad_(True)
    results = []
    for form in (block.forward, block.composed):
        block.zero_grad(set_to_none=True)
        with parametrize.cached():
            y = form(u)
            (gu,) = torch.autograd.grad((y * y).sum(), u, create_graph=True)  # (B, C, H, W)
            gu.norm().backward()
        results.append([y.detach(), gu.detach()] + [p.grad.clone() for p in block.parameters()])
    assert len(results[0]) == 2 + 8  # 4 weights (spectral norm's originals) and 4 biases
    for ours, layers in zip(*results):
        torch.testing.assert_close(ours, layers, rtol=1e-10, atol=1e-12)


def test_a_hook_on_a_projection_of_the_explicit_block_sees_it_called() -> None:
    torch.manual_seed(4)
    block, seen = RelationalBlock(8, fused=False), []
    u = torch.randn(2, 8, 4, 4)
    plain = block(u)
    handle = block.e.register_forward_hook(lambda *a: seen.append(1))
    hooked = block(u)
    handle.remove()
    assert seen == [1]
    torch.testing.assert_close(hooked, plain, rtol=1e-5, atol=1e-6)


def test_relational_block_is_permutation_equivariant() -> None:
    torch.manual_seed(2)
    block = RelationalBlock(8)
    u = torch.randn(2, 8, 6, 6)
    perm = torch.randperm(36)
    permuted = u.flatten(2)[:, :, perm].view_as(u)
    out = block(u).flatten(2)
    out_of_permuted = block(permuted).flatten(2)
    torch.testing.assert_close(out_of_permuted, out[:, :, perm], rtol=1e-5, atol=1e-5)
    # a 3x3 convolution (positional) is not: the check above can tell the difference
    conv = nn.Conv2d(8, 8, 3, padding=1)
    assert not torch.allclose(conv(permuted).flatten(2), conv(u).flatten(2)[:, :, perm], atol=1e-3)


@pytest.mark.parametrize(
    ("kernel", "stride", "padding", "shape"),
    [((3, 3, 3), (2, 2, 2), (1, 1, 1), (3, 16, 42, 42)), ((3, 1, 1), (2, 1, 1), (1, 0, 0), (3, 8, 21, 21))],
)
@pytest.mark.parametrize("channels_last", [False, True])
def test_channel_space_pool_is_max_pool3d(kernel, stride, padding, shape, channels_last) -> None:
    """The two-2D-pool implementation gives max_pool3d's values bit for bit, and its gradients: the same input
    elements receive gradient, the same sums up to float rounding (overlapping windows add in another order)."""
    x = torch.randn(*shape, generator=torch.Generator().manual_seed(0))
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    x.requires_grad_(True)
    ref_x = x.detach().clone().contiguous().requires_grad_(True)
    out = ChannelSpacePool(kernel, stride, padding)(x)
    ref = torch.nn.functional.max_pool3d(ref_x.unsqueeze(1), kernel, stride, padding).squeeze(1)
    assert out.shape == ref.shape and torch.equal(out, ref)
    g = torch.randn(ref.shape, generator=torch.Generator().manual_seed(1))
    out.backward(g)
    ref.backward(g)
    assert torch.equal(x.grad != 0, ref_x.grad != 0)
    torch.testing.assert_close(x.grad, ref_x.grad, rtol=0, atol=1e-5)


@pytest.mark.parametrize("relational", [False, True])
def test_agent_stack_equals_the_paper_layer_order(relational: bool) -> None:
    """ReLU after each pool (the implementation) == conv -> ReLU -> MaxPool3D (the paper), values and gradients."""
    torch.manual_seed(0)
    enc = AgentStack(4, relational=relational)
    x = torch.randint(0, 256, (3, 4, 84, 84), dtype=torch.uint8)

    def paper_order(x: torch.Tensor) -> torch.Tensor:
        mods = list(enc.convs)
        h, i = nn.Conv2d.forward(mods[0], x.float() / 255.0), 1  # x/255, then the first conv as a plain one
        while i < len(mods):
            if isinstance(mods[i], ChannelSpacePool):
                assert isinstance(mods[i + 1], nn.ReLU)
                pool = mods[i]
                h = torch.nn.functional.max_pool3d(
                    torch.relu(h).unsqueeze(1), pool.kernel, pool.stride, pool.padding
                ).squeeze(1)
                i += 2
            else:
                h = mods[i](h)
                i += 1
        return enc.fc(h)

    out, ref = enc(x), paper_order(x)
    torch.testing.assert_close(out, ref, rtol=1e-4, atol=1e-5)
    grads = torch.autograd.grad(out.sum(), list(enc.parameters()))
    ref_grads = torch.autograd.grad(ref.sum(), list(enc.parameters()))
    for g, r in zip(grads, ref_grads, strict=True):
        torch.testing.assert_close(g, r, rtol=1e-3, atol=1e-4)


def test_residual_block_is_pre_activation_bottleneck_with_skip() -> None:
    block = ResidualBlock(8, 4)
    convs = [m for m in block.body if isinstance(m, nn.Conv2d)]
    assert [c.kernel_size for c in convs] == [(1, 1), (3, 3), (1, 1)]
    assert [(c.in_channels, c.out_channels) for c in convs] == [(8, 4), (4, 4), (4, 8)]
    assert [type(m) for m in block.body][::2] == [nn.ReLU] * 3  # ReLU before every conv
    for c in convs:
        nn.init.zeros_(c.weight)
        nn.init.zeros_(c.bias)
    u = torch.randn(2, 8, 5, 5)
    torch.testing.assert_close(block(u), u)  # zero body: identity skip


# --------------------------------------------------------------------------------------------- gradients


def _assert_all_grads(module: nn.Module, who: str) -> None:
    for name, p in module.named_parameters():
        assert p.grad is not None, f"{who}: no gradient reaches {name}"
        assert p.grad.abs().sum() > 0, f"{who}: zero gradient at {name}"


def test_gradients_reach_every_parameter() -> None:
    torch.manual_seed(3)
    x = pixels(4, 4)
    for arch in ARCHS:
        actor = build_actor(arch, 4, 3)
        (actor.log_prob(x, torch.randn(4, 3)).sum() + actor.entropy(x).sum()).backward()
        _assert_all_grads(actor, f"actor/{arch}")
        critic = build_critic(arch, 4)
        critic(x).pow(2).sum().backward()
        _assert_all_grads(critic, f"critic/{arch}")
    for relational in (True, False):
        disc = Discriminator(4, relational=relational)
        disc(x).sum().backward()
        _assert_all_grads(disc, f"discriminator(relational={relational})")
    actor = Actor(MLPEncoder(11), 3, state_dependent_std=True)
    actor.log_prob(torch.randn(4, 11), torch.randn(4, 3)).sum().backward()
    _assert_all_grads(actor, "mlp actor")


# ----------------------------------------------------------------------------------------- spectral norm


def _layers(disc: Discriminator) -> list[nn.Module]:
    return [m for m in disc.modules() if isinstance(m, nn.Conv2d | nn.Linear)]


def _sigma(layer: nn.Module) -> float:
    return torch.linalg.matrix_norm(layer.weight.detach().flatten(1), ord=2).item()


def _train_discriminator(disc: Discriminator, steps: int, lr: float) -> None:
    opt = torch.optim.Adam(disc.parameters(), lr=lr)
    labels_expert_is_one = torch.cat([torch.ones(8), torch.zeros(8)])
    for step in range(steps):  # fresh expert / agent minibatches every step, as in training
        expert, agent = pixels(8, 4, seed=2 * step), pixels(8, 4, seed=2 * step + 1)
        logits = disc(torch.cat([expert, agent]))  # logits_expert_is_high
        loss = nn.functional.binary_cross_entropy_with_logits(logits, labels_expert_is_one)
        opt.zero_grad()
        loss.backward()
        opt.step()


@pytest.mark.parametrize("lr", [3e-4])
def test_every_reward_network_layer_stays_spectrally_normalised_after_optimiser_steps(lr: float) -> None:
    torch.manual_seed(4)
    disc = Discriminator(4, relational=True)
    layers = _layers(disc)
    assert len(layers) == 5 + 2 * 4 + 2  # 5 convs, q/k/v/e in two relational blocks, FC and logit
    assert all(nn.utils.parametrize.is_parametrized(m, "weight") for m in layers)
    _train_discriminator(disc, steps=40, lr=lr)
    disc.eval()
    sigmas = [_sigma(m) for m in layers]
    assert max(sigmas) <= 1.0 + 0.03, sigmas
    assert min(sigmas) >= 0.97, sigmas  # normalised to 1, not collapsed
    # the same training without spectral normalisation leaves layers with norm > 1: the check can fail
    raw = Discriminator(4, relational=True, spectral_norm=False)
    _train_discriminator(raw, steps=5, lr=lr)
    assert max(_sigma(m) for m in _layers(raw)) > 1.05


# ------------------------------------------------------------------------------------------------ heads
def test_gaussian_log_prob_is_normal_log_prob() -> None:
    # the action's log-probability without a distribution object: the same floats, bit for bit
    gen = torch.Generator().manual_seed(3)
    mean = torch.randn(64, 6, generator=gen) * 3
    std = torch.rand(64, 6, generator=gen) * 2 + 1e-3
    value = torch.randn(64, 6, generator=gen) * 5
    expected = torch.distributions.Normal(mean, std).log_prob(value)
    assert torch.equal(gaussian_log_prob(mean, std, value), expected)
    assert torch.equal(
        gaussian_log_prob(mean[:1].double(), std[:1].double(), value[:1].double()),
        torch.distributions.Normal(mean[:1].double(), std[:1].double()).log_prob(value[:1].double()),
    )


def test_actor_gaussian_head() -> None:
    torch.manual_seed(5)
    actor = Actor(MLPEncoder(11, hidden=(32, 32)), 3)
    obs = torch.randn(7, 11)
    mean, log_std = actor(obs)
    torch.testing.assert_close(log_std, torch.full((7, 3), math.log(0.6)))
    # entropy of a diagonal Gaussian: sum over dims of 0.5 log(2 pi e sigma^2)
    expected = 3 * 0.5 * math.log(2 * math.pi * math.e * 0.36)
    torch.testing.assert_close(actor.entropy(obs), torch.full((7,), expected))
    action, logp = actor.act(obs, generator=torch.Generator().manual_seed(0))
    again, logp2 = actor.act(obs, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(action, again)
    torch.testing.assert_close(logp, actor.log_prob(obs, action))
    det, _ = actor.act(obs, deterministic=True)
    torch.testing.assert_close(det, mean)
    # policy-mean head starts small (orthogonal gain 0.01)
    assert mean.abs().max() < 0.1


def test_initialisation_gains() -> None:
    enc = MLPEncoder(20, hidden=(64,))
    actor, critic = Actor(enc, 4), Critic(MLPEncoder(20, hidden=(64,)))
    # orthogonal init: W W^T = gain^2 I (rows <= cols)
    for layer, gain in ((actor.mean, 0.01), (critic.value, 1.0)):
        w = layer.weight.detach()
        torch.testing.assert_close(w @ w.T, gain**2 * torch.eye(w.shape[0]), rtol=1e-4, atol=1e-6)
        assert layer.bias.abs().max() == 0
    w = enc.net[0].weight.detach()  # (64, 20): columns orthogonal
    torch.testing.assert_close(w.T @ w, 2.0 * torch.eye(20), rtol=1e-4, atol=1e-5)


def test_mlp_encoder_layer_norm_and_bad_config() -> None:
    enc = MLPEncoder(5, hidden=(16, 8), activation="relu", layer_norm=True)
    assert enc.out_dim == 8 and sum(isinstance(m, nn.LayerNorm) for m in enc.modules()) == 2
    with pytest.raises(
        ConfigError, match=r"activation='gelu' is not supported; valid choices: \['relu', 'tanh'\]"
    ):
        MLPEncoder(5, activation="gelu")
    with pytest.raises(ConfigError, match="obs_dim=0 must be >= 1"):
        MLPEncoder(0)
    with pytest.raises(ConfigError, match="action_dim=0 must be >= 1"):
        Actor(MLPEncoder(3), 0)
    with pytest.raises(ConfigError, match="has no `out_dim`"):
        Critic(nn.Linear(3, 3))


def test_dense_layers_have_layer_norm() -> None:
    for arch in ARCHS:
        enc = build_encoder(arch, 4)
        assert isinstance(enc.fc[1], nn.LayerNorm), arch
    assert isinstance(Discriminator(4).fc[1], nn.LayerNorm)


def test_bf16_autocast_keeps_float32_outputs_and_close_values() -> None:
    torch.manual_seed(6)
    x = pixels(4, 4)
    actor, disc = build_actor("nonlocal", 4, 3), Discriminator(4).eval()
    with torch.no_grad():
        ref_mean, ref_logit = actor(x)[0], disc(x)
        with autocast_context("cpu", enabled=True):
            mean, logit = actor(x)[0], disc(x)
    assert mean.dtype == torch.float32 and logit.dtype == torch.float32
    torch.testing.assert_close(mean, ref_mean, rtol=0.1, atol=2e-3)
    torch.testing.assert_close(logit, ref_logit, rtol=0.1, atol=2e-2)
    with autocast_context("cpu", enabled=False):
        assert not torch.is_autocast_enabled("cpu")


# --------------------------------------------------------------------------------------------- variants


def test_variants_follow_the_paper_table() -> None:
    table = {n: (v.reward, v.policy, v.value) for n, v in VARIANTS.items()}
    assert table == {
        "baseline": (False, False, False),
        "rm-l-l": (True, False, False),
        "rm-l-nl": (True, False, True),
        "rm-nl-nl": (True, True, True),
    }
    for name, (reward, policy, value) in table.items():
        assert build_actor(name, 4, 3).encoder.relational is policy
        assert build_critic(name, 4).encoder.relational is value
        assert build_discriminator(name, 4).relational is reward
        assert get_variant(name).name == name


def test_unknown_names_list_the_valid_ones() -> None:
    with pytest.raises(ConfigError) as e:
        get_variant("rm-nl-l")
    assert str(e.value).startswith(
        "unknown variant 'rm-nl-l': expected one of baseline, rm-l-l, rm-l-nl, rm-nl-nl"
    )
    with pytest.raises(
        ConfigError, match="unknown architecture 'resnet': expected one of nature, impala, local"
    ):
        build_encoder("resnet", 4)
    with pytest.raises(ConfigError, match=r"expected a variant \(baseline, rm-l-l, rm-l-nl, rm-nl-nl\)"):
        build_actor("big", 4, 3)
    with pytest.raises(ConfigError, match="unknown variant 'nature'"):
        build_discriminator("nature", 4)


# ---------------------------------------------------------------------------------------- architecture table


def _local_flops(relational: bool) -> int:
    """The paper convention computed by hand for the Local / Non-Local agent (k=4, grayscale, Hopper head)."""
    n = 21 * 21
    macs = 42 * 42 * 16 * 4 * 49 + 2 * n * (8 * 4 + 4 * 4 * 9 + 4 * 8) + 2 * n * (4 * 8 + 8 * 8 * 9 + 8 * 4)
    macs += 1764 * 256 + 256 * 3
    bias = 42 * 42 * 16 + 2 * n * (4 + 4 + 8) + 2 * n * (8 + 8 + 4) + 256 + 3
    pool = 16 * 42 * 42 + 8 * n
    relu = 2 * n * (8 + 4 + 4) + 2 * n * (4 + 8 + 8)
    if relational:
        macs += 3 * n * 8 * 4 + n * 4 * 8
        bias += 3 * n * 4 + n * 8
    return 2 * (macs + bias + pool + relu)


def test_architecture_table_equals_the_module_counts() -> None:
    rows = {r["name"]: r for r in arch_table.table()}
    assert list(rows) == [name for name, _ in arch_table.ROWS]
    for name, row in rows.items():
        module = arch_table.build_row_module(name, 4, 3)
        assert row["params"] == sum(p.numel() for p in module.parameters()), name
        ln = sum(p.numel() for m in module.modules() if isinstance(m, nn.LayerNorm) for p in m.parameters())
        assert row["params_without_layernorm"] == row["params"] - ln
    # parameters counted by hand: the widths reproduce the paper exactly (without LayerNorm's 512)
    assert rows["local"]["params_without_layernorm"] == 457534  # paper 0.4575M
    assert rows["nonlocal"]["params_without_layernorm"] == 457682  # paper 0.4577M
    assert rows["impala"]["params_without_layernorm"] == 500182  # paper 0.5002M
    assert rows["nature"]["params_without_layernorm"] == 1685670  # standard Nature CNN
    assert rows["local"]["flops"] == _local_flops(False) == 13711862
    assert rows["nonlocal"]["flops"] == _local_flops(True) == 13842398
    # the full count adds the attention products: 2 x 2 x N^2 x C/2 multiply-adds at N = 441, C/2 = 4
    extra_attn = 2 * 2 * 441 * 441 * 4
    assert rows["nonlocal"]["flops_full"] - rows["local"]["flops_full"] >= extra_attn
    assert [rows[n]["conv_layers"] for n in ("nature", "impala", "local", "nonlocal")] == [3, 15, 13, 15]
    assert rows["reward-relational"]["conv_layers"] == 5 + 2 * 2
    assert rows["reward-baseline"]["conv_layers"] == 5
    for name in ("impala", "local", "nonlocal"):  # the 5% target
        assert abs(rows[name]["params_rel_diff"]) < 0.05 and abs(rows[name]["flops_rel_diff"]) < 0.05, name
    assert abs(rows["impala"]["flops"] - 84.52e6) < 0.005e6


def test_conv_depth_counts_the_longest_chain() -> None:
    # two convs in parallel then one: depth 2, not 3
    class Branchy(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.a, self.b, self.c = nn.Conv2d(1, 2, 1), nn.Conv2d(1, 2, 1), nn.Conv2d(2, 2, 1)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            x = x.float()
            return self.c(self.a(x) + self.b(x)) + x

    m = arch_table.measure(Branchy(), 1)
    assert m.conv_depth == 2
    assert m.macs == 84 * 84 * 2 * (1 + 1 + 2) and m.bias == 84 * 84 * 2 * 3


def test_arch_table_cli_json() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "rm_discriminator.experiments.arch_table", "--json"],
        capture_output=True,
        text=True,
        check=True,
        env=ONE_THREAD_ENV,
    ).stdout
    rows = json.loads(out)
    assert isinstance(rows, list) and {"name", "params", "flops", "conv_layers"} <= set(rows[0])
    assert [r["name"] for r in rows][:4] == ["nature", "impala", "local", "nonlocal"]
    text = arch_table.render(arch_table.table())
    assert "Non-Local agent" in text and "paper convention" in text and "13.84M" in text
