"""The C kernels of rm_policy.cpu_kernels against PyTorch's operators, at the agents' sizes.

    python bench/cpu_kernels.py [--batch 128] [--positions 441] [--dim 4] [--threads 2] [--repeats 10]

Attention: the C kernel, PyTorch's flash kernel and the explicit map;
``softmax_j(q_i . k_j) v_j`` on ``(B, N, d)`` float32 tensors at the agents' size (B = 128 PPO minibatch, N = 21 x
21 positions, d = 4 channels). Each form's largest error against a float64 explicit softmax (values and the
three input gradients, relative to the largest reference entry) is printed beside it. Channel max-pool: the C
kernel and PyTorch's ``max_pool1d`` over the channels of the agents' two pools (16 -> 8 and 8 -> 4 channels at
21 x 21, channels_last), float32 and bfloat16. The whole first pool of the agents (MaxPool3D 3x3x3, stride 2,
padding 1: 16 x 42 x 42 -> 8 x 21 x 21): the one-pass C kernel, a spatial ``max_pool2d`` then the channel C kernel
(the form before it), and ``max_pool3d``. Forward alone and forward + backward, best of ``--repeats`` with the
forms alternating, so the printed ratios hold on a loaded machine. The agents' stem (7x7 convolution of the uint8
pixels) and first pool: the fused node, whose backward sums the weight gradient from the pool's winners, against
the convolution followed by the one-pass pool (and the gradient's relative difference between the two). The
agents' bottleneck residual blocks (8 channels with 4 inside, 4 with 8 inside, at 21 x 21, float32 channels_last)
and relational block (8 channels): the C kernels against the composed layers, to the input, weight and bias
gradients. The input gradient of the reward network's first convolution (4-frame stacks: 4 input channels, 4x4,
stride 2): the C kernel against oneDNN's.

``--baseline-rev REV`` instead times the kernels of git revision REV against the current ones in one process
(REV's ``cpu_kernels.c`` built with the current flags, the two builds alternating in every repeat): the two
residual blocks, the attention, the relational block, and a value-network step of the Non-Local agent (forward
and backward, B = ``--batch``), each with its speed-up and the largest relative difference of the values and
gradients between the builds.
"""

from __future__ import annotations

import argparse
import subprocess
import tempfile
import time
from pathlib import Path

import torch
import torch.nn.functional as F
from worktree import REPO, commit

from rm_msgs_py.runtime import keep_freed_memory
from rm_policy import cpu_kernels
from rm_policy.nets import ATTENTION_CHUNK_BYTES, _attention_map


def flash(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    return F.scaled_dot_product_attention(q.unsqueeze(1), k.unsqueeze(1), v.unsqueeze(1), scale=1.0).squeeze(
        1
    )


def explicit(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    chunk = max(1, ATTENTION_CHUNK_BYTES // (4 * q.shape[1] ** 2))
    parts = [
        torch.bmm(_attention_map(q[i : i + chunk], k[i : i + chunk]), v[i : i + chunk])
        for i in range(0, len(q), chunk)
    ]
    return torch.cat(parts)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=128)
    p.add_argument("--positions", type=int, default=441)
    p.add_argument("--dim", type=int, default=4)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--baseline-rev", default=None, help="compare with the kernels of this git revision")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    keep_freed_memory()  # as a Learner does: a new tensor reuses freed pages instead of faulting fresh ones in
    if cpu_kernels.library() is None:
        raise SystemExit("attention_kernels: the C kernel could not be built here (see the warning above)")
    if args.baseline_rev is not None:
        versus(args, baseline_build(args.baseline_rev))
        return
    forms = {"c-kernel": cpu_kernels.small_head_attention, "sdpa-flash": flash, "explicit": explicit}
    g = torch.Generator().manual_seed(0)
    q, k, v = (
        torch.randn(args.batch, args.positions, args.dim, generator=g).requires_grad_() for _ in range(3)
    )
    dout = torch.randn(args.batch, args.positions, args.dim, generator=g)
    ref = torch.softmax(q.double() @ k.double().transpose(1, 2), -1) @ v.double()
    ref_grads = torch.autograd.grad(ref, (q, k, v), dout.double())
    errors = {}
    for name, f in forms.items():
        out = f(q, k, v)
        grads = torch.autograd.grad(out, (q, k, v), dout)
        errors[name] = max(
            float((a.detach().double() - b.detach().double()).abs().max() / b.detach().double().abs().max())
            for a, b in zip((out, *grads), (ref, *ref_grads), strict=True)
        )
    best = {name: [float("inf"), float("inf")] for name in forms}
    for _ in range(args.repeats):
        for name, f in forms.items():
            t0 = time.perf_counter()
            out = f(q, k, v)
            t1 = time.perf_counter()
            torch.autograd.grad(out, (q, k, v), dout)
            t2 = time.perf_counter()
            best[name][0] = min(best[name][0], t1 - t0)
            best[name][1] = min(best[name][1], t2 - t0)
    base = best["sdpa-flash"]
    print(
        f"B={args.batch} N={args.positions} d={args.dim} threads={args.threads} (best of {args.repeats}, ms)"
    )
    print(
        f"{'form':12s} {'forward':>8s} {'fwd+bwd':>8s} {'x flash fwd':>11s} {'x flash f+b':>11s} {'max rel err':>11s}"
    )
    for name, (fwd, both) in best.items():
        print(
            f"{name:12s} {1e3 * fwd:8.2f} {1e3 * both:8.2f} {base[0] / fwd:11.2f} {base[1] / both:11.2f} "
            f"{errors[name]:11.1e}"
        )
    pools(args)
    space_channel_pools(args)
    stem_pools(args)
    blocks(args)
    first_input_gradient(args)


def torch_channel_pool(x: torch.Tensor) -> torch.Tensor:
    b, c, h, w = x.shape
    y = F.max_pool1d(x.permute(0, 2, 3, 1).reshape(b * h * w, 1, c), 3, 2, 1)  # (B H W, 1, C')
    return y.view(b, h, w, -1).permute(0, 3, 1, 2)


def best_pool_times(forms: dict, x: torch.Tensor, repeats: int) -> dict[str, list[float]]:
    """Per form, the best forward and forward + backward seconds over ``repeats`` (the forms alternating)."""
    best = {name: [float("inf"), float("inf")] for name in forms}
    for _ in range(repeats):
        for name, f in forms.items():
            t0 = time.perf_counter()
            y = f(x)
            t1 = time.perf_counter()
            torch.autograd.grad(y, x, torch.ones_like(y))
            t2 = time.perf_counter()
            best[name][0] = min(best[name][0], t1 - t0)
            best[name][1] = min(best[name][1], t2 - t0)
    return best


def pools(args: argparse.Namespace) -> None:
    print(
        f"\nchannel max-pool, kernel 3 stride 2 pad 1, B={args.batch} at 21x21, channels_last (best of {args.repeats}, ms)"
    )
    print(
        f"{'channels':10s} {'dtype':9s} {'form':12s} {'forward':>8s} {'fwd+bwd':>8s} {'x torch f+b':>11s} {'equal':>6s}"
    )
    forms = {"c-kernel": lambda x: cpu_kernels.channel_max_pool(x, 3, 2, 1), "max_pool1d": torch_channel_pool}
    for c in (16, 8):
        for dtype in (torch.float32, torch.bfloat16):
            g = torch.Generator().manual_seed(c)
            x = torch.randn(args.batch, c, 21, 21, generator=g).to(dtype)
            x = x.contiguous(memory_format=torch.channels_last).requires_grad_()
            equal = {name: torch.equal(f(x), torch_channel_pool(x)) for name, f in forms.items()}
            best = best_pool_times(forms, x, args.repeats)
            print_pool_rows(f"{c:>2d} -> {c // 2:<4d} {str(dtype)[6:]:9s}", best, "max_pool1d", 12, 11, equal)


def print_pool_rows(
    label: str, best: dict, reference: str, name_width: int, ratio_width: int, equal: dict[str, bool]
) -> None:
    """One row per form: forward and forward + backward (ms), the reference's forward + backward over the form's,
    whether its values equal the reference operator's."""
    for name, (fwd, both) in best.items():
        ratio = best[reference][1] / both
        print(
            f"{label} {name:{name_width}s} {1e3 * fwd:8.2f} {1e3 * both:8.2f} {ratio:{ratio_width}.2f} "
            f"{str(equal[name]):>6s}"
        )


def space_channel_pools(args: argparse.Namespace) -> None:
    """The agents' first MaxPool3D in its three forms (values checked equal to max_pool3d's)."""
    kernel, stride, pad = (3, 3, 3), (2, 2, 2), (1, 1, 1)
    print(
        f"\nMaxPool3D 3x3x3 stride 2 pad 1, B={args.batch} 16x42x42 -> 8x21x21, channels_last "
        f"(best of {args.repeats}, ms)"
    )
    print(f"{'dtype':9s} {'form':22s} {'forward':>8s} {'fwd+bwd':>8s} {'x 2-pass f+b':>12s} {'equal':>6s}")
    forms = {
        "c-kernel (one pass)": lambda x: cpu_kernels.space_channel_max_pool(x, kernel, stride, pad),
        "max_pool2d + channel": lambda x: cpu_kernels.channel_max_pool(F.max_pool2d(x, 3, 2, 1), 3, 2, 1),
        "max_pool3d": lambda x: F.max_pool3d(x.unsqueeze(1), kernel, stride, pad).squeeze(1),
    }
    for dtype in (torch.float32, torch.bfloat16):
        x = torch.randn(args.batch, 16, 42, 42, generator=torch.Generator().manual_seed(42)).to(dtype)
        x = x.contiguous(memory_format=torch.channels_last).requires_grad_()
        ref = forms["max_pool3d"](x)
        equal = {name: torch.equal(f(x), ref) for name, f in forms.items()}
        best = best_pool_times(forms, x, args.repeats)
        print_pool_rows(f"{str(dtype)[6:]:9s}", best, "max_pool2d + channel", 22, 12, equal)


def stem_pools(args: argparse.Namespace) -> None:
    """The agents' 7x7 stem and first pool: the fused node (its weight gradient from the pool's winners) against the
    convolution followed by the one-pass pool, timed to the stem's weight and bias gradients."""
    from rm_policy.nets import ChannelSpacePool, pixels_as_input

    pool_args = ((3, 3, 3), (2, 2, 2), (1, 1, 1))
    pool = ChannelSpacePool(*pool_args)
    torch.manual_seed(0)
    conv = torch.nn.Conv2d(4, 16, 7, 2, 3).to(memory_format=torch.channels_last)
    x = torch.randint(
        0, 256, (args.batch, 4, 84, 84), dtype=torch.uint8, generator=torch.Generator().manual_seed(1)
    )
    x = x.contiguous(memory_format=torch.channels_last)
    forms = {
        "c-kernel (fused)": lambda: cpu_kernels.conv_space_channel_max_pool(x, conv, conv.weight, pool_args),
        "conv + pool": lambda: pool(conv(pixels_as_input(x))),
    }
    print(
        f"\nstem conv 7x7 s2 (4 -> 16 channels, 84x84) + MaxPool3D, B={args.batch}, to the weight gradient "
        f"(best of {args.repeats}, ms)"
    )
    print(
        f"{'mode':6s} {'form':18s} {'forward':>8s} {'fwd+bwd':>8s} {'x composed':>10s} {'equal':>6s} {'grad rel':>9s}"
    )
    for bf16 in (False, True):
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            outs = {name: f() for name, f in forms.items()}
            dy = torch.relu(
                torch.randn(outs["conv + pool"].shape, generator=torch.Generator().manual_seed(2))
            )
            dy = dy.to(outs["conv + pool"].dtype)  # half of it zero, as after the stack's ReLU
            grads = {name: torch.autograd.grad(y, conv.weight, dy)[0] for name, y in outs.items()}
            best = {name: [float("inf"), float("inf")] for name in forms}
            for _ in range(args.repeats):
                for name, f in forms.items():
                    t0 = time.perf_counter()
                    y = f()
                    t1 = time.perf_counter()
                    torch.autograd.grad(y, (conv.weight, conv.bias), dy)
                    t2 = time.perf_counter()
                    best[name][0] = min(best[name][0], t1 - t0)
                    best[name][1] = min(best[name][1], t2 - t0)
        ref = grads["conv + pool"]
        for name, (fwd, both) in best.items():
            rel = float((grads[name] - ref).norm() / ref.norm())
            print(
                f"{'bf16' if bf16 else 'fp32':6s} {name:18s} {1e3 * fwd:8.2f} {1e3 * both:8.2f} "
                f"{best['conv + pool'][1] / both:10.2f} {str(torch.equal(outs[name], outs['conv + pool'])):>6s} {rel:9.1e}"
            )


def largest_relative_difference(got: list[torch.Tensor], want: list[torch.Tensor]) -> float:
    """The largest difference of paired tensors relative to the reference's largest entry, that floored at 1e-3 of
    the largest entry of all (k's bias gradient is 0 up to rounding: the softmax ignores a constant added to a
    row's logits)."""
    floor = 1e-3 * max(float(b.detach().abs().max()) for b in want)
    return max(
        float((a.detach() - b.detach()).abs().max()) / max(float(b.detach().abs().max()), floor)
        for a, b in zip(got, want, strict=True)
    )


def blocks(args: argparse.Namespace) -> None:
    """The agents' two bottleneck residual blocks and their relational block: the C kernels against the composed
    layers (the relational block's: PyTorch's projections around the attention kernel), forward and to every
    gradient, with the largest relative difference of the values and gradients between the two."""
    from rm_policy.nets import RelationalBlock, ResidualBlock

    print(
        f"\nthe blocks at 21x21, B={args.batch}: residual ReLU-1x1-ReLU-3x3-ReLU-1x1 + skip; relational q, k, v, "
        f"attention, e + skip (best of {args.repeats}, ms)"
    )
    print(
        f"{'block':14s} {'form':12s} {'forward':>8s} {'fwd+bwd':>8s} {'x composed':>10s} {'max rel diff':>12s}"
    )
    cases = []
    for c, inner in ((8, 4), (4, 8)):
        torch.manual_seed(0)
        block = ResidualBlock(c, inner).to(memory_format=torch.channels_last)
        convs = block.body[1], block.body[3], block.body[5]
        cases.append(
            (
                f"residual {c}/{inner}",
                c,
                block,
                lambda x, convs=convs: cpu_kernels.residual_block(x, *convs),
                lambda x, block=block: x + block.body(x),
            )
        )
    torch.manual_seed(0)
    rel = RelationalBlock(8).to(memory_format=torch.channels_last)
    convs = rel.q, rel.k, rel.v, rel.e
    cases.append(("relational 8", 8, rel, lambda u: cpu_kernels.relational_block(u, *convs), rel.composed))
    for label, c, block, kernel, composed in cases:
        x = torch.randn(args.batch, c, 21, 21, generator=torch.Generator().manual_seed(1))
        x = x.contiguous(memory_format=torch.channels_last).requires_grad_()
        dy = torch.randn(x.shape, generator=torch.Generator().manual_seed(2))
        dy = dy.contiguous(memory_format=torch.channels_last)
        forms = {"c-kernel": kernel, "composed": composed}
        inputs = [x, *block.parameters()]
        results = {name: [f(x), *torch.autograd.grad(f(x), inputs, dy)] for name, f in forms.items()}
        diff = largest_relative_difference(results["c-kernel"], results["composed"])
        best = {name: [float("inf"), float("inf")] for name in forms}
        for _ in range(args.repeats):
            for name, f in forms.items():
                t0 = time.perf_counter()
                y = f(x)
                t1 = time.perf_counter()
                torch.autograd.grad(y, inputs, dy)
                t2 = time.perf_counter()
                best[name][0] = min(best[name][0], t1 - t0)
                best[name][1] = min(best[name][1], t2 - t0)
        for name, (fwd, both) in best.items():
            print(
                f"{label:14s} {name:12s} {1e3 * fwd:8.2f} {1e3 * both:8.2f} "
                f"{best['composed'][1] / both:10.2f} {diff if name == 'c-kernel' else 0.0:12.1e}"
            )


def first_input_gradient(args: argparse.Namespace) -> None:
    """The input gradient of the reward network's first convolution (4 -> 16 channels, 4x4, stride 2, 84x84,
    channels_last): the C kernel against oneDNN's, with the largest relative difference between the two."""
    g = torch.Generator().manual_seed(3)
    gz = torch.randn(args.batch, 16, 42, 42, generator=g).contiguous(memory_format=torch.channels_last)
    weight = torch.randn(16, 4, 4, 4, generator=g)
    shape = (args.batch, 4, 84, 84)
    x = torch.empty(shape).contiguous(memory_format=torch.channels_last)  # read for its shape and layout
    conv = ([2, 2], [1, 1], [1, 1], 1)
    forms = {
        "c-kernel": lambda: cpu_kernels.conv_input_grad(gz, weight, shape, *conv),
        "oneDNN": lambda: torch.ops.aten.convolution_backward(
            gz, x, weight, None, *conv[:3], False, [0, 0], 1, [True, False, False]
        )[0],
    }
    diff = largest_relative_difference([forms["c-kernel"]()], [forms["oneDNN"]()])
    best = {name: float("inf") for name in forms}
    for _ in range(args.repeats):
        for name, f in forms.items():
            t0 = time.perf_counter()
            f()
            best[name] = min(best[name], time.perf_counter() - t0)
    print(
        f"\nthe reward network's first input gradient, 16 -> 4 channels, 4x4 stride 2, 84x84, B={args.batch}, "
        f"channels_last (best of {args.repeats}, ms)"
    )
    print(f"{'form':12s} {'ms':>8s} {'x oneDNN':>9s} {'max rel diff':>12s}")
    for name, t in best.items():
        print(
            f"{name:12s} {1e3 * t:8.2f} {best['oneDNN'] / t:9.2f} {diff if name == 'c-kernel' else 0.0:12.1e}"
        )


def baseline_build(rev: str):
    """The kernels of git revision ``rev`` (its cpu_kernels.c, built with the current flags and declarations)."""
    path = "src/rm_policy/rm_policy/cpu_kernels.c"
    shown = subprocess.run(
        ["git", "-C", str(REPO), "show", f"{commit(rev)}:{path}"], capture_output=True, text=True
    )
    if shown.returncode != 0:
        raise SystemExit(f"--baseline-rev {rev}: it has no {path} ({shown.stderr.strip()})")
    with tempfile.TemporaryDirectory() as tmp:
        source = Path(tmp) / "cpu_kernels.c"
        source.write_text(shown.stdout)
        try:
            return cpu_kernels.build_other(source)
        except (RuntimeError, OSError, AttributeError) as exc:
            raise SystemExit(
                f"--baseline-rev {rev}: its kernels cannot be loaded with the current declarations ({exc}); "
                "pick a revision whose cpu_kernels.c has the same kernel signatures"
            ) from exc


def versus(args: argparse.Namespace, old) -> None:
    """The current kernels against ``old``'s at the agents' sizes, alternating in each repeat."""
    from rm_policy.nets import RelationalBlock, ResidualBlock
    from rm_policy.variants import build_critic

    g = torch.Generator().manual_seed(0)
    residual = {}
    for c, inner in ((8, 4), (4, 8)):
        torch.manual_seed(0)
        block = ResidualBlock(c, inner).to(memory_format=torch.channels_last)
        x = torch.randn(args.batch, c, 21, 21, generator=g).contiguous(memory_format=torch.channels_last)
        residual[c, inner] = (block, x.requires_grad_())
    qkv = [torch.randn(args.batch, args.positions, args.dim, generator=g).requires_grad_() for _ in range(3)]
    torch.manual_seed(0)
    rel = RelationalBlock(8).to(memory_format=torch.channels_last)
    convs = rel.q, rel.k, rel.v, rel.e
    u = torch.randn(args.batch, 8, 21, 21, generator=g).contiguous(memory_format=torch.channels_last)
    u.requires_grad_()
    critic = build_critic("rm-nl-nl", 4).to(memory_format=torch.channels_last)
    pixels = torch.randint(0, 256, (args.batch, 4, 84, 84), dtype=torch.uint8, generator=g)
    pixels = pixels.contiguous(memory_format=torch.channels_last)
    cases = {
        f"residual block B={args.batch} {c}/{inner}x21x21": (
            lambda block=block, x=x: cpu_kernels.residual_block(x, *block.body[1::2]),
            [x, *block.parameters()],
        )
        for (c, inner), (block, x) in residual.items()
    }
    cases |= {
        f"attention B={args.batch} N={args.positions} d={args.dim}": (
            lambda: cpu_kernels.small_head_attention(*qkv),
            qkv,
        ),
        f"relational block B={args.batch} 8x21x21": (
            lambda: cpu_kernels.relational_block(u, *convs),
            [u, *rel.parameters()],
        ),
        f"value network rm-nl-nl B={args.batch}": (lambda: critic(pixels), list(critic.parameters())),
    }
    builds = {"old": old, "new": cpu_kernels.library()}
    print(
        f"the kernels of {args.baseline_rev} (old) against the current ones (new), threads={args.threads}, "
        f"best of {args.repeats} alternating repeats (ms)"
    )
    print(
        f"{'case':36s} {'old fwd':>8s} {'new fwd':>8s} {'old f+b':>8s} {'new f+b':>8s} {'f+b x':>6s} {'max rel diff':>12s}"
    )
    for label, (forward, inputs) in cases.items():
        results = {}
        for name, lib in builds.items():
            with cpu_kernels.using(lib):
                y = forward()
                results[name] = [y, *torch.autograd.grad(y, inputs, torch.ones_like(y))]
        diff = largest_relative_difference(results["new"], results["old"])
        best = {name: [float("inf"), float("inf")] for name in builds}
        for _ in range(args.repeats):
            for name, lib in builds.items():
                with cpu_kernels.using(lib):
                    t0 = time.perf_counter()
                    y = forward()
                    t1 = time.perf_counter()
                    torch.autograd.grad(y, inputs, torch.ones_like(y))
                    t2 = time.perf_counter()
                best[name][0] = min(best[name][0], t1 - t0)
                best[name][1] = min(best[name][1], t2 - t0)
        (of, ob), (nf, nb) = best["old"], best["new"]
        print(
            f"{label:36s} {1e3 * of:8.2f} {1e3 * nf:8.2f} {1e3 * ob:8.2f} {1e3 * nb:8.2f} {ob / nb:6.2f} {diff:12.1e}"
        )


if __name__ == "__main__":
    main()
