"""Measured architecture table: parameters, FLOPs of one forward pass and convolutional depth.

``python -m rm_discriminator.experiments.arch_table [--json] [--k 4] [--colors 1] [--action-dim 3]``

Every number is measured from the built module, never typed in:

* **params**: ``sum(p.numel())`` over the module: the policy (stack + Gaussian head 256 -> action dim + the
  log-std vector, as the paper counts), or the reward network. ``params_without_layernorm`` leaves out the
  LayerNorm gains/biases (the paper's figures do not include them).
* **flops**: one forward pass at batch 1, counted by intercepting every torch function call made on
  activations (``torch.overrides.TorchFunctionMode``). *Paper convention* (reproduces the paper's four figures):
  ``2 x (multiply-adds of convs and dense layers + bias adds + max-pool input elements + ReLU elements of the
  agents' bottleneck residual blocks)``; attention matrix products and other element-wise work not counted.
  *Full count*: the same ``2 x`` rule over every operation: all multiply-adds including the relational
  block's two attention matrix products, bias adds, pooling inputs, and the output elements of every
  element-wise op (every activation, residual addition, x/255, softmax, LayerNorm).
* **conv_layers**: the longest chain of convolutions from input to output (parallel q/k/v convs count once,
  skip connections do not shorten it), tracked per tensor during the same pass.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn
from torch.overrides import TorchFunctionMode
from torch.utils._pytree import tree_flatten

from rm_discriminator.core.reward_net import build_discriminator
from rm_policy.nets import FRAME_SIZE, ChannelSpacePool, RelationalBlock, ResidualBlock
from rm_policy.variants import build_actor

PAPER = {
    "nature": (1.276e6, 16.62e6, 3),
    "impala": (0.5002e6, 84.52e6, 15),
    "local": (0.4575e6, 13.71e6, 13),
    "nonlocal": (0.4577e6, 13.84e6, 15),
}
"""The paper's architecture-comparison table: (parameters, FLOPs, convolutional layers), k=4 grayscale."""

ROWS = (
    ("nature", "Nature CNN"),
    ("impala", "Large IMPALA"),
    ("local", "Local agent"),
    ("nonlocal", "Non-Local agent"),
    ("reward-relational", "Reward net (RM)"),
    ("reward-baseline", "Reward net (baseline)"),
)
"""Table rows: (name, label)."""

_VIEW_OPS = {"view", "reshape", "flatten", "unsqueeze", "squeeze", "transpose", "permute", "expand",
             "expand_as", "contiguous", "float", "to", "__getitem__", "size", "dim", "t", "detach",
             "clone", "type_as", "dtype", "shape", "numel", "cat", "is_contiguous"}  # fmt: skip
_ELEMENTWISE = {"relu": 1, "leaky_relu": 1, "add": 1, "__add__": 1, "__radd__": 1, "__iadd__": 1,
                "div": 1, "__truediv__": 1, "mul": 1, "__mul__": 1, "sub": 1, "__sub__": 1,
                "softmax": 1, "layer_norm": 1, "tanh": 1, "sigmoid": 1, "exp": 1}  # fmt: skip


@dataclass
class Measure:
    """What one forward pass cost, by category (element or multiply-add counts, not yet x 2)."""

    macs: int = 0
    """Multiply-adds of convolutions and dense layers."""
    attn_macs: int = 0
    """Multiply-adds of matrix products between activations (the relational block's attention)."""
    bias: int = 0
    """Bias additions (one per output element of a conv / dense layer with a bias)."""
    pool_in: int = 0
    """Input elements of max-pooling layers."""
    res_relu: int = 0
    """Elements of the ReLU pre-activations inside bottleneck (1x1-3x3-1x1) residual blocks."""
    elementwise: int = 0
    """Output elements of every element-wise op (including ``res_relu``)."""
    conv_depth: int = 0
    """Longest chain of convolutions from input to output."""

    @property
    def flops_paper(self) -> int:
        """FLOPs in the paper's convention: 2 x (MACs + bias adds + pool inputs + bottleneck ReLU elements)."""
        return 2 * (self.macs + self.bias + self.pool_in + self.res_relu)

    @property
    def flops_full(self) -> int:
        """FLOPs of every operation: 2 x (all MACs incl. attention + bias adds + pool inputs + element-wise)."""
        return 2 * (self.macs + self.attn_macs + self.bias + self.pool_in + self.elementwise)


def _name(func) -> str:
    return getattr(func, "__name__", str(func))


class _CountMode(TorchFunctionMode):
    """Counts operations on activations (tensors derived from the input) and tracks the conv depth."""

    def __init__(self, measure: Measure, bottleneck_stack: list[bool], pool_stack: list[int]):
        super().__init__()
        self.m = measure
        self.in_pool = pool_stack  # non-empty inside a ChannelSpacePool (counted once, by its input)
        self.depth: dict[int, int] = {}
        self.keep: list[torch.Tensor] = []  # keeps tracked tensors alive so their ids stay unique
        self.bottleneck = bottleneck_stack

    def track(self, t: torch.Tensor, depth: int) -> None:
        self.depth[id(t)] = depth
        self.keep.append(t)

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        inputs = [t for t in tree_flatten((args, kwargs))[0] if isinstance(t, torch.Tensor)]
        tracked = [t for t in inputs if id(t) in self.depth]
        if not tracked:
            return out
        depth = max(self.depth[id(t)] for t in tracked)
        name = _name(func)
        outs = [t for t in tree_flatten(out)[0] if isinstance(t, torch.Tensor)]
        m = self.m
        if func is F.conv2d:
            w = args[1]
            bias = args[2] if len(args) > 2 else kwargs.get("bias")
            m.macs += outs[0].numel() * w.shape[1] * w.shape[2] * w.shape[3]
            m.bias += outs[0].numel() if bias is not None else 0
            depth += 1
        elif func is F.linear:
            w = args[1]
            bias = args[2] if len(args) > 2 else kwargs.get("bias")
            m.macs += outs[0].numel() * w.shape[1]
            m.bias += outs[0].numel() if bias is not None else 0
        elif name in (
            "max_pool1d",
            "max_pool2d",
            "max_pool3d",
            "max_pool2d_with_indices",
            "max_pool3d_with_indices",
        ):
            if not self.in_pool:
                m.pool_in += args[0].numel()
        elif name in ("bmm", "matmul", "__matmul__"):
            a, b = args[0], args[1]
            m.attn_macs += a.numel() * b.shape[-1]
        elif name == "scaled_dot_product_attention":
            q, k = args[0], args[1]  # (B, 1, N, d): q k^T and attn v as two bmm, plus the softmax of the map
            n_keys = k.shape[-2]
            m.attn_macs += 2 * q.numel() * n_keys
            m.elementwise += q.numel() // q.shape[-1] * n_keys
        elif name in _ELEMENTWISE:
            m.elementwise += _ELEMENTWISE[name] * outs[0].numel()
            if name == "relu" and self.bottleneck and self.bottleneck[-1]:
                m.res_relu += outs[0].numel()
        elif name not in _VIEW_OPS and not name.startswith("__get"):
            raise NotImplementedError(f"arch_table: no FLOP rule for torch function {name!r}; add one")
        for t in outs:
            self.track(t, depth)
        return out


def _enter_pool(m: Measure, pools: list[int], x: torch.Tensor) -> None:
    m.pool_in += x.numel()
    pools.append(1)


def measure(module: nn.Module, in_channels: int) -> Measure:
    """Count the FLOPs / conv depth of one forward pass of ``module`` at batch 1 (eval mode, no grad)."""
    m = Measure()
    stack: list[bool] = []
    pools: list[int] = []
    hooks = []
    for sub in module.modules():
        if isinstance(sub, ResidualBlock):
            is_bottleneck = 1 in sub.kernel_sizes
            hooks.append(sub.register_forward_pre_hook(lambda *_a, b=is_bottleneck: stack.append(b)))
            hooks.append(sub.register_forward_hook(lambda *_a: [stack.pop(), None][1]))  # must return None
        if isinstance(sub, RelationalBlock):
            # its 1x1 projections counted as the convolutions they are: a hook on one makes the block call its layers
            hooks.append(sub.q.register_forward_hook(lambda *_a: None))
        if isinstance(sub, ChannelSpacePool):  # one 3D max-pool in the paper's count, however it is computed
            hooks.append(sub.register_forward_pre_hook(lambda _mod, args: _enter_pool(m, pools, args[0])))
            hooks.append(sub.register_forward_hook(lambda *_a: [pools.pop(), None][1]))  # must return None
    was_training = module.training
    module.eval()
    x = torch.zeros(1, in_channels, FRAME_SIZE, FRAME_SIZE, dtype=torch.uint8)
    try:
        with torch.no_grad(), _CountMode(m, stack, pools) as mode:
            mode.track(x, 0)
            out = module(x)
            outs = [t for t in tree_flatten(out)[0] if isinstance(t, torch.Tensor)]
            m.conv_depth = max(mode.depth.get(id(t), 0) for t in outs)
    finally:
        for h in hooks:
            h.remove()
        module.train(was_training)
    return m


def count_params(module: nn.Module, include_layernorm: bool = True) -> int:
    """Number of parameters of ``module`` (optionally without the LayerNorm gains / biases)."""
    total = sum(p.numel() for p in module.parameters())
    if not include_layernorm:
        total -= sum(
            p.numel() for sub in module.modules() if isinstance(sub, nn.LayerNorm) for p in sub.parameters()
        )
    return total


def build_row_module(name: str, in_channels: int, action_dim: int) -> nn.Module:
    """The module measured for table row ``name``: a policy (stack + Gaussian head) or a reward network."""
    if name == "reward-relational":
        return build_discriminator("rm-l-l", in_channels)
    if name == "reward-baseline":
        return build_discriminator("baseline", in_channels)
    return build_actor(name, in_channels, action_dim)


def rel(measured: float, paper: float) -> float:
    """Relative difference ``measured / paper - 1``."""
    return measured / paper - 1.0


def table(k: int = 4, colors: int = 1, action_dim: int = 3) -> list[dict]:
    """One dict per row: measured figures, the paper's, and the relative differences."""
    rows = []
    for name, label in ROWS:
        module = build_row_module(name, colors * k, action_dim)
        m = measure(module, colors * k)
        row = {
            "name": name,
            "label": label,
            "params": count_params(module),
            "params_without_layernorm": count_params(module, include_layernorm=False),
            "flops": m.flops_paper,
            "flops_full": m.flops_full,
            "conv_layers": m.conv_depth,
        }
        if name in PAPER and (k, colors, action_dim) == (4, 1, 3):
            p_params, p_flops, p_conv = PAPER[name]
            row |= {
                "paper_params": p_params,
                "paper_flops": p_flops,
                "paper_conv_layers": p_conv,
                "params_rel_diff": rel(row["params"], p_params),
                "params_without_layernorm_rel_diff": rel(row["params_without_layernorm"], p_params),
                "flops_rel_diff": rel(row["flops"], p_flops),
            }
        rows.append(row)
    return rows


def _fmt_m(x: float | None, digits: int = 4) -> str:
    return "-" if x is None else f"{x / 1e6:.{digits}f}M"


def _fmt_pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:+.2f}%"


def render(rows: list[dict]) -> str:
    """The table as aligned text, the FLOP conventions stated underneath."""
    head = ["architecture", "params", "paper", "diff", "params-LN", "diff", "FLOPs", "paper", "diff",
            "FLOPs(full)", "conv", "paper"]  # fmt: skip
    lines = [head]
    for r in rows:
        lines.append([
            r["label"], _fmt_m(r["params"]), _fmt_m(r.get("paper_params")), _fmt_pct(r.get("params_rel_diff")),
            _fmt_m(r["params_without_layernorm"]), _fmt_pct(r.get("params_without_layernorm_rel_diff")),
            _fmt_m(r["flops"], 2), _fmt_m(r.get("paper_flops"), 2), _fmt_pct(r.get("flops_rel_diff")),
            _fmt_m(r["flops_full"], 2), str(r["conv_layers"]), str(r.get("paper_conv_layers", "-")),
        ])  # fmt: skip
    widths = [max(len(row[i]) for row in lines) for i in range(len(head))]
    out = ["  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths)))
           for row in lines]  # fmt: skip
    out.insert(1, "-" * len(out[0]))
    out += [
        "",
        "params: every parameter of the policy (stack + Gaussian head + log-std) or reward network;",
        "params-LN: without the LayerNorm gains/biases (the paper's figures leave them out).",
        "FLOPs (paper convention, reproduces the paper): 2 x (multiply-adds + bias adds + max-pool input elements",
        "  + ReLU elements in bottleneck residual blocks); attention matrix products not counted.",
        "FLOPs(full): 2 x (all multiply-adds incl. attention products + bias adds + pool inputs + every",
        "  element-wise op's output elements). Batch 1, measured from the module by intercepting torch calls.",
        "conv: longest chain of convolutions input -> output.",
    ]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m rm_discriminator.experiments.arch_table", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--json", action="store_true", help="print a JSON list of row objects instead")
    parser.add_argument("--k", type=int, default=4, help="stacked frames k (paper table: 4)")
    parser.add_argument("--colors", type=int, default=1, choices=(1, 3), help="#colors (paper table: 1)")
    parser.add_argument("--action-dim", type=int, default=3, help="policy head width (paper: Hopper, 3)")
    args = parser.parse_args(argv)
    if args.k < 1:
        parser.error(f"--k {args.k}: expected k >= 1 stacked frames")
    rows = table(args.k, args.colors, args.action_dim)
    print(json.dumps(rows, indent=2) if args.json else render(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
