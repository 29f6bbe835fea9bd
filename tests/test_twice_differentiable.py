"""TwiceDifferentiableConv2d: the same values and gradients as nn.Conv2d at first and second order."""

from __future__ import annotations

import pytest
import torch
from torch import nn
from torch.nn.utils import parametrize

from rm_discriminator.core.gail import discriminator_loss, gradient_penalty
from rm_discriminator.core.reward_net import Discriminator
from rm_discriminator.core.twice_differentiable import TwiceDifferentiableConv2d, with_builtin_double_backward

SHAPES = [  # (in, out, kernel, stride, padding, input hw, bias)
    (3, 4, 4, 2, 1, 9, True),  # the reward network's convs, an odd size (output_padding)
    (2, 3, 3, 1, 0, 6, False),
    (4, 2, 1, 1, 0, 5, True),
    (
        4,
        16,
        4,
        2,
        1,
        10,
        True,
    ),  # the first layer on 4-frame stacks: channels_last, its input gradient by a C kernel
]


def _pair(cin, cout, k, s, p, bias, dtype=torch.float64, seed=0):
    torch.manual_seed(seed)
    fast = TwiceDifferentiableConv2d(cin, cout, k, stride=s, padding=p, bias=bias).to(dtype)
    ref = nn.Conv2d(cin, cout, k, stride=s, padding=p, bias=bias).to(dtype)
    ref.load_state_dict(fast.state_dict())
    return fast, ref


@pytest.mark.parametrize("cin,cout,k,s,p,hw,bias", SHAPES)
def test_gradcheck_and_gradgradcheck_in_float64(cin, cout, k, s, p, hw, bias):
    fast, _ = _pair(cin, cout, k, s, p, bias)
    x = torch.randn(2, cin, hw, hw, dtype=torch.float64, requires_grad=True)
    params = [fast.weight] + ([fast.bias] if bias else [])

    def f(x, *ps):
        return fast._conv_forward(x, ps[0], ps[1] if bias else None)

    assert torch.autograd.gradcheck(f, (x, *params))
    assert torch.autograd.gradgradcheck(f, (x, *params))


@pytest.mark.parametrize("channels_last", [False, True])
@pytest.mark.parametrize("cin,cout,k,s,p,hw,bias", SHAPES)
def test_equals_nn_conv2d_at_first_and_second_order(cin, cout, k, s, p, hw, bias, channels_last):
    fast, ref = _pair(cin, cout, k, s, p, bias, dtype=torch.float32)
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    x0 = torch.randn(3, cin, hw, hw).contiguous(memory_format=fmt)
    results = []
    for conv in (fast, ref):
        conv.zero_grad(set_to_none=True)
        x = x0.clone().requires_grad_(True)
        y = conv(x)
        # a penalty on the input gradient (as the gradient penalty) plus the output itself
        (gx,) = torch.autograd.grad((y * y).sum(), x, create_graph=True)
        loss = gx.pow(2).sum() + y.sum()
        loss.backward()
        results.append((y.detach(), gx.detach(), x.grad, conv.weight.grad, conv.bias.grad if bias else None))
    for a, b in zip(*results):
        if a is None:
            assert b is None
        else:
            assert torch.allclose(a, b, rtol=1e-5, atol=1e-5)
    assert results[0][1].is_contiguous(memory_format=fmt)  # the input gradient keeps the input's layout


def test_weight_gradient_under_create_graph_is_differentiable():
    """Asked for the weight's gradient with create_graph, it returns nn.Conv2d's, and that can be differentiated."""
    fast, ref = _pair(3, 4, 4, 2, 1, True)
    x = torch.randn(2, 3, 8, 8, dtype=torch.float64, requires_grad=True)
    outs = []
    for conv in (fast, ref):
        conv.zero_grad(set_to_none=True)
        gx, gw = torch.autograd.grad(conv(x).pow(2).sum(), (x, conv.weight), create_graph=True)
        (d2,) = torch.autograd.grad(gw.pow(2).sum() + gx.sum(), x)
        outs.append((gw.detach(), d2))
    assert torch.allclose(outs[0][0], outs[1][0]) and torch.allclose(outs[0][1], outs[1][1])


def test_string_padding_is_refused_with_the_fix():
    with pytest.raises(ValueError, match=r"padding='same'.*expected an explicit numeric padding"):
        TwiceDifferentiableConv2d(2, 2, 3, padding="same")


@pytest.mark.parametrize("relational,spectral_norm", [(False, False), (False, True), (True, True)])
@pytest.mark.parametrize("channels_last", [False, True])
def test_discriminator_gradient_penalty_step_equals_plain_convolutions(
    relational, spectral_norm, channels_last
):
    torch.manual_seed(0)
    disc = Discriminator(4, relational=relational, spectral_norm=spectral_norm)
    if channels_last:
        disc = disc.to(memory_format=torch.channels_last)
    assert sum(isinstance(m, TwiceDifferentiableConv2d) for m in disc.convs) == 5
    ref = with_builtin_double_backward(disc)
    g = torch.Generator().manual_seed(1)
    agent = torch.randint(0, 256, (6, 4, 84, 84), generator=g, dtype=torch.uint8)
    expert = torch.randint(0, 256, (6, 4, 84, 84), generator=g, dtype=torch.uint8)
    if channels_last:
        agent, expert = (t.contiguous(memory_format=torch.channels_last) for t in (agent, expert))
    grads = []
    for net in (disc, ref):
        with parametrize.cached():
            logits = net(torch.cat([agent, expert]))
            loss, _ = discriminator_loss(logits[:6], logits[6:])
            gp, _ = gradient_penalty(net, expert, agent, generator=torch.Generator().manual_seed(2))
        net.zero_grad(set_to_none=True)
        (loss + 10.0 * gp).backward()
        grads.append([p.grad for p in net.parameters()])
    assert len(grads[0]) == len(grads[1])
    for a, b in zip(*grads):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-7)


def test_under_bf16_autocast_it_computes_in_bf16_as_nn_conv2d_does():
    """Under CPU bf16 autocast (``precision: bf16``), a discriminator update with the gradient penalty runs and
    gives nn.Conv2d's autocast gradients (float32, on the float32 parameters), up to bf16 rounding."""
    torch.manual_seed(0)
    disc = Discriminator(4, relational=True, spectral_norm=True)
    ref = with_builtin_double_backward(disc)
    g = torch.Generator().manual_seed(1)
    agent = torch.randint(0, 256, (4, 4, 84, 84), generator=g, dtype=torch.uint8)
    expert = torch.randint(0, 256, (4, 4, 84, 84), generator=g, dtype=torch.uint8)
    grads, dtypes = [], []
    for net in (disc, ref):
        with parametrize.cached(), torch.autocast("cpu", dtype=torch.bfloat16):
            dtypes.append(net.convs[0](expert.float()).dtype)
            logits = net(torch.cat([agent, expert]))
            loss, _ = discriminator_loss(logits[:4], logits[4:])
            gp, _ = gradient_penalty(net, expert, agent, generator=torch.Generator().manual_seed(2))
        net.zero_grad(set_to_none=True)
        (loss + 10.0 * gp).backward()
        grads.append(torch.cat([p.grad.flatten() for p in net.parameters()]))
    assert dtypes == [torch.bfloat16, torch.bfloat16]
    assert grads[0].dtype == torch.float32
    cosine = float(torch.nn.functional.cosine_similarity(grads[0], grads[1], dim=0))
    assert cosine > 0.999, cosine
