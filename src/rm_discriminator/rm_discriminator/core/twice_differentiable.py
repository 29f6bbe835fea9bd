"""A 2-D convolution whose input gradient is differentiated again by PyTorch's fast convolution kernels.

The gradient penalty differentiates the reward network's input gradient ``d logit / d x`` with respect to the
network's weights. For a convolution ``z = conv(x, W)`` that input gradient is ``gx = conv_transpose(gz, W)``,
and its derivatives are two ordinary kernels: ``d<ggx, gx>/d gz = conv(ggx, W)`` (a forward convolution) and
``d<ggx, gx>/d W = the weight gradient of conv(ggx, W) at output gradient gz``. PyTorch's built-in double
backward of a convolution (``_convolution_double_backward``) computes the second one as a forward convolution of
batch-and-channel-swapped tensors with a kernel as large as the image (42x42 for the first layer), which oneDNN
runs at a small fraction of the machine's speed and with layout copies. :class:`TwiceDifferentiableConv2d` is an
``nn.Conv2d`` that computes the same values with the two ordinary kernels; spectral normalisation and every
other parametrisation of its weight work as for ``nn.Conv2d``. The input gradient of the reward network's first
layer (4 input channels, 4x4, stride 2), which oneDNN computes at a small fraction of the machine's speed, is
rm_policy.cpu_kernels' C kernel on CPU.
"""

from __future__ import annotations

import copy
import functools

import torch
import torch.nn.functional as F
from torch import nn

from rm_policy import cpu_kernels

_aten = torch.ops.aten


def _will_compute(ctx, index: int) -> bool:
    """Whether this backward pass needs the gradient of input ``index`` of the node ``ctx``.

    ``ctx.needs_input_grad`` says whether the input requires grad at all; a ``torch.autograd.grad(...,
    inputs=...)`` call that does not reach it (the gradient penalty asks only for ``d logit / d x``, and the
    spectrally normalised weight is computed from the parameter) skips it, as PyTorch's own convolution node does.
    Where PyTorch cannot tell (a leaf weight inside ``torch.autograd.grad``), the gradient is computed.
    """
    if not ctx.needs_input_grad[index]:
        return False
    node = ctx.next_functions[index][0]
    if node is None:
        return True
    try:
        return bool(torch._C._will_engine_execute_node(node))
    except RuntimeError:  # a leaf inside torch.autograd.grad
        return True


class _InputGrad(torch.autograd.Function):
    """``gx = conv_transpose(gz, W)``, the input gradient of a convolution, with a fast backward."""

    @staticmethod
    def forward(ctx, gz, weight, input_shape, stride, padding, dilation, groups):
        ctx.save_for_backward(gz, weight)
        ctx.conv = (stride, padding, dilation, groups)
        gx = cpu_kernels.conv_input_grad(gz, weight, input_shape, stride, padding, dilation, groups)
        if gx is not None:  # the first layer on 4-frame stacks, on CPU: oneDNN's 4-channel kernel is slow
            return gx
        fmt = (
            torch.channels_last
            if gz.is_contiguous(memory_format=torch.channels_last)
            else torch.contiguous_format
        )
        # read for its shape and layout only
        shape_only = torch.empty(input_shape, dtype=gz.dtype, device=gz.device, memory_format=fmt)
        gx, _, _ = _aten.convolution_backward(
            gz,
            shape_only,
            weight,
            None,
            stride,
            padding,
            dilation,
            False,
            [0, 0],
            groups,
            [True, False, False],
        )
        return gx

    @staticmethod
    def backward(ctx, ggx):
        gz, weight = ctx.saved_tensors
        stride, padding, dilation, groups = ctx.conv
        d_gz = d_weight = None
        if _will_compute(ctx, 0):
            d_gz = F.conv2d(ggx, weight, None, stride, padding, dilation, groups)
        if _will_compute(ctx, 1):
            _, d_weight, _ = _aten.convolution_backward(
                gz, ggx, weight, None, stride, padding, dilation, False, [0, 0], groups, [False, True, False]
            )
        return d_gz, d_weight, None, None, None, None, None


class _Conv2d(torch.autograd.Function):
    """``conv2d(x, W, b)`` whose input gradient is an :class:`_InputGrad` (differentiable with fast kernels)."""

    @staticmethod
    def forward(ctx, x, weight, bias, stride, padding, dilation, groups):
        ctx.save_for_backward(x, weight)
        ctx.conv = (stride, padding, dilation, groups)
        ctx.has_bias = bias is not None
        return F.conv2d(x, weight, bias, stride, padding, dilation, groups)

    @staticmethod
    def backward(ctx, gz):
        x, weight = ctx.saved_tensors
        stride, padding, dilation, groups = ctx.conv
        need_x, need_w = _will_compute(ctx, 0), _will_compute(ctx, 1)
        need_b = ctx.has_bias and _will_compute(ctx, 2)
        if not torch.is_grad_enabled():  # an ordinary backward: one call, as nn.Conv2d's
            gx, mask = None, [need_x, need_w, need_b]
        else:  # create_graph: the input gradient through _InputGrad; the weight's and bias's (when this backward
            # asks for them) by the convolution's own differentiable kernel
            gx = (
                _InputGrad.apply(gz, weight, tuple(x.shape), stride, padding, dilation, groups)
                if need_x
                else None
            )
            mask = [False, need_w, need_b]
        gw = gb = None
        if any(mask):
            bias_sizes = [weight.shape[0]] if ctx.has_bias else None
            gx_, gw, gb = _aten.convolution_backward(
                gz, x, weight, bias_sizes, stride, padding, dilation, False, [0, 0], groups, mask
            )
            gx = gx if gx is not None else gx_
        return gx, gw, gb, None, None, None, None


class TwiceDifferentiableConv2d(nn.Conv2d):
    """``nn.Conv2d`` (zero padding) whose input gradient's own gradient uses the ordinary convolution kernels.

    The same values and gradients as ``nn.Conv2d`` up to floating-point rounding, at any order of
    differentiation; only the speed of a gradient of an input gradient (the gradient penalty) differs.
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        if self.padding_mode != "zeros" or isinstance(self.padding, str):
            raise ValueError(
                f"TwiceDifferentiableConv2d: padding={self.padding!r}, padding_mode={self.padding_mode!r}; "
                "expected an explicit numeric padding with padding_mode 'zeros' (use nn.Conv2d otherwise)"
            )

    def _conv_forward(
        self, input: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None
    ) -> torch.Tensor:
        conv = (list(self.stride), list(self.padding), list(self.dilation), self.groups)
        device = input.device.type
        if not torch.is_autocast_enabled(device):
            return _Conv2d.apply(input, weight, bias, *conv)
        # autocast would cast inside _Conv2d's forward only, and its backward would then meet the float32 tensors
        # it saved: cast here as autocast casts nn.Conv2d's operands (differentiably, so the gradients reach the
        # float32 parameters), and run the kernels on those
        dtype = torch.get_autocast_dtype(device)
        input, weight = input.to(dtype), weight.to(dtype)
        bias = bias.to(dtype) if bias is not None else None
        with torch.autocast(device, enabled=False):
            return _Conv2d.apply(input, weight, bias, *conv)


def with_builtin_double_backward(module: nn.Module) -> nn.Module:
    """A deep copy of ``module`` whose TwiceDifferentiableConv2d layers compute with ``nn.Conv2d``'s own method
    (PyTorch's built-in double backward); parameters and parametrisations, spectral norm included, are copied as
    they are. The reference for checking and timing TwiceDifferentiableConv2d."""
    ref = copy.deepcopy(module)
    for m in ref.modules():
        if isinstance(m, TwiceDifferentiableConv2d):
            m._conv_forward = functools.partial(nn.Conv2d._conv_forward, m)
    return ref
