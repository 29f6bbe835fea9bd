"""rm_policy.cpu_kernels: the small-head C attention against a float64 reference, its gradients, stability and
threads; the channel max-pool and the whole (channel, space) max-pool against PyTorch's pooling (values, winners,
gradients, ties, NaN, bf16); the bottleneck residual block against the composed layers in float64; the once-differentiable guard; the fallback to PyTorch's operators when the kernels cannot be built."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys

import pytest
import torch
import torch.nn.functional as F

from rm_policy import cpu_kernels
from rm_policy.cpu_kernels import channel_max_pool, small_head_attention, space_channel_max_pool
from rm_policy.nets import ChannelSpacePool, RelationalBlock, ResidualBlock


def reference(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """softmax_j(q_i . k_j) v_j in float64, the (N, N) map explicit."""
    return torch.softmax(q.double() @ k.double().transpose(1, 2), dim=-1) @ v.double()  # (B, N, d)


def inputs(b: int, n: int, d: int, seed: int, scale: float = 1.0) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return [(scale * torch.randn(b, n, d, generator=g)).requires_grad_() for _ in range(3)]


def test_the_kernel_builds_here() -> None:
    assert cpu_kernels.library() is not None, "the C kernel did not build on this machine (see the warning)"


@pytest.mark.parametrize(
    ("b", "n", "d"), [(3, 441, 4), (2, 100, 4), (2, 48, 4), (3, 7, 4), (5, 25, 1), (1, 37, 3), (2, 64, 9)]
)
def test_values_and_gradients_match_the_explicit_softmax(b: int, n: int, d: int) -> None:
    q, k, v = inputs(b, n, d, seed=n + d)
    out = small_head_attention(q, k, v)
    assert out is not None and out.shape == (b, n, d) and out.dtype == torch.float32
    ref = reference(q, k, v)
    torch.testing.assert_close(out.double(), ref, rtol=1e-5, atol=1e-6)
    g = torch.randn(b, n, d, generator=torch.Generator().manual_seed(1))
    grads = torch.autograd.grad(out, (q, k, v), g)
    ref_grads = torch.autograd.grad(ref, (q, k, v), g.double())
    for name, got, want in zip("qkv", grads, ref_grads, strict=True):
        assert got.shape == want.shape, name
        torch.testing.assert_close(
            got.double(), want.double(), rtol=1e-4, atol=1e-5, msg=lambda m, name=name: f"d{name}: {m}"
        )


def test_large_logits_stay_finite_and_exact() -> None:
    """Rows whose logits reach +-1000 (a one-hot softmax) and whose exponentials would overflow float32."""
    q, k, v = inputs(2, 81, 4, seed=3, scale=16.0)
    out = small_head_attention(q, k, v)
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out.double(), reference(q, k, v), rtol=1e-4, atol=1e-4)
    grads = torch.autograd.grad(out.sum(), (q, k, v))
    assert all(torch.isfinite(g).all() for g in grads)


@pytest.mark.parametrize("n", [441, 100, 7])
def test_a_nan_query_gives_a_nan_row_as_the_softmax_does(n: int) -> None:
    """A NaN in one query makes its output row NaN (every exponential path passes a NaN on); the other rows and
    samples stay as the explicit softmax computes them."""
    q, k, v = inputs(2, n, 4, seed=5)
    with torch.no_grad():
        q[0, n // 2, 1] = float("nan")
    out = small_head_attention(q, k, v).detach()
    ref = reference(q, k, v).detach()
    assert torch.isnan(out[0, n // 2]).all()
    assert torch.isnan(ref[0, n // 2]).all()
    keep = torch.ones(2, n, dtype=torch.bool)
    keep[0, n // 2] = False
    torch.testing.assert_close(out[keep].double(), ref[keep], rtol=1e-5, atol=1e-6)


def test_one_or_two_threads_give_the_same_bits() -> None:
    q, k, v = inputs(6, 49, 4, seed=4)
    threads = torch.get_num_threads()
    results = []
    try:
        for t in (1, 2):
            torch.set_num_threads(t)
            out = small_head_attention(q, k, v)
            results.append((out, *torch.autograd.grad(out.sum(), (q, k, v))))
    finally:
        torch.set_num_threads(threads)
    for a, b in zip(*results, strict=True):
        assert torch.equal(a, b)


@contextlib.contextmanager
def counted(monkeypatch, function: type[torch.autograd.Function]):
    """The calls of ``function.apply`` inside the block (each call appends 1), the real one still running."""
    calls: list[int] = []
    real = function.apply
    with monkeypatch.context() as m:
        m.setattr(function, "apply", lambda *a: calls.append(1) or real(*a))
        yield calls


@pytest.mark.parametrize("whole_block", [True, False])
def test_the_relational_block_uses_it_and_agrees_with_the_explicit_block(monkeypatch, whole_block) -> None:
    """The fused block takes the whole-block kernel, or, where that one does not apply (here: switched off), the
    attention kernel between PyTorch's projections."""
    torch.manual_seed(5)
    fused, explicit = RelationalBlock(8, fused=True), RelationalBlock(8, fused=False)
    explicit.load_state_dict(fused.state_dict())
    u = torch.randn(2, 8, 21, 21).contiguous(memory_format=torch.channels_last).requires_grad_()
    if not whole_block:
        monkeypatch.setattr(cpu_kernels, "relational_block", lambda *a: None)
    kernel = cpu_kernels._RelationalBlock if whole_block else cpu_kernels._SmallHeadAttention
    with counted(monkeypatch, kernel) as calls:
        out = fused(u)
    assert calls == [1]
    torch.testing.assert_close(out, explicit(u), rtol=1e-5, atol=1e-5)
    (g_fused,) = torch.autograd.grad(out.sum(), u)
    (g_explicit,) = torch.autograd.grad(explicit(u).sum(), u)
    torch.testing.assert_close(g_fused, g_explicit, rtol=1e-4, atol=1e-5)


def test_a_second_derivative_is_refused_with_the_fix() -> None:
    q, k, v = inputs(1, 16, 4, seed=6)
    with pytest.raises(RuntimeError, match=r"differentiable once.*RelationalBlock\(fused=False\)"):
        torch.autograd.grad(small_head_attention(q, k, v).pow(2).sum(), q, create_graph=True)


def test_other_devices_and_dtypes_are_left_to_the_caller() -> None:
    q, k, v = (x.detach().double() for x in inputs(1, 9, 4, seed=7))
    assert small_head_attention(q, k, v) is None


def torch_channel_pool(x: torch.Tensor, kernel: int, stride: int, pad: int) -> torch.Tensor:
    """PyTorch's max-pooling over the channel axis: the reference."""
    b, c, h, w = x.shape
    y = F.max_pool1d(x.permute(0, 2, 3, 1).reshape(b * h * w, 1, c), kernel, stride, pad)  # (B H W, 1, C')
    return y.view(b, h, w, -1).permute(0, 3, 1, 2)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize(
    ("c", "kernel", "stride", "pad"), [(16, 3, 2, 1), (8, 3, 2, 1), (7, 2, 1, 0), (5, 3, 3, 1)]
)
def test_channel_pool_equals_pytorch_values_and_gradients(
    dtype, c: int, kernel: int, stride: int, pad: int
) -> None:
    g = torch.Generator().manual_seed(c * 10 + kernel)
    # integer values make ties common: the first maximum of a window must win, as in PyTorch
    base = (
        torch.randint(-3, 4, (3, c, 5, 6), generator=g)
        .to(dtype)
        .contiguous(memory_format=torch.channels_last)
    )
    x1, x2 = base.clone().requires_grad_(), base.clone().requires_grad_()
    y = channel_max_pool(x1, kernel, stride, pad)
    ref = torch_channel_pool(x2, kernel, stride, pad)
    assert y is not None and y.dtype == dtype and y.is_contiguous(memory_format=torch.channels_last)
    assert torch.equal(y, ref)
    dy = torch.randn(ref.shape, generator=g).to(dtype)
    (dx,) = torch.autograd.grad(y, x1, dy)
    (dx_ref,) = torch.autograd.grad(ref, x2, dy)
    assert dx.dtype == dtype
    if dtype == torch.float32:
        assert torch.equal(dx, dx_ref)
    else:  # an input in two windows sums two bf16 gradients: rounded once here, per addition in PyTorch
        torch.testing.assert_close(dx.float(), dx_ref.float(), rtol=1e-2, atol=1e-2)


def test_channel_pool_propagates_nan_and_inf() -> None:
    x = torch.zeros(1, 6, 1, 2).contiguous(memory_format=torch.channels_last)
    x[0, 2, 0, 0] = float("nan")
    x[0, 4, 0, 1] = float("inf")
    y = channel_max_pool(x, 3, 2, 1)
    torch.testing.assert_close(y, torch_channel_pool(x, 3, 2, 1), equal_nan=True)
    assert y[0, 1, 0, 0].isnan() and y[0, 2, 0, 1] == float("inf")


def test_channel_pool_leaves_other_layouts_and_devices_to_the_caller() -> None:
    assert channel_max_pool(torch.randn(1, 8, 3, 3), 3, 2, 1) is None  # NCHW
    assert (
        channel_max_pool(
            torch.randn(1, 8, 3, 3).double().contiguous(memory_format=torch.channels_last), 3, 2, 1
        )
        is None
    )


POOLS_3D = [  # (kernel, stride, padding) as (channels, height, width), input (B, C, H, W)
    ((3, 3, 3), (2, 2, 2), (1, 1, 1), (3, 16, 42, 42)),  # the agents' first pool
    ((3, 3, 3), (2, 2, 2), (1, 1, 1), (2, 7, 9, 6)),  # odd sizes: clipped windows at every edge
    ((3, 3, 3), (2, 2, 2), (1, 1, 1), (2, 16, 9, 7)),  # 16 channels (one vector per pixel), clipped windows
    ((2, 3, 2), (1, 2, 3), (0, 1, 1), (2, 5, 8, 7)),
    ((2, 3, 2), (1, 2, 3), (0, 1, 1), (2, 16, 8, 7)),
    ((1, 2, 2), (1, 2, 2), (0, 0, 0), (1, 3, 4, 4)),
]


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize(("kernel", "stride", "padding", "shape"), POOLS_3D)
def test_space_channel_pool_equals_max_pool3d_values_and_gradients(
    kernel, stride, padding, shape, dtype
) -> None:
    """The reference is max_pool3d in float32 on the same values (bf16 values are exact in float32); a bf16
    gradient is that float32 sum rounded once."""
    g = torch.Generator().manual_seed(sum(shape))
    # integer values make ties common: the first maximum in (c, h, w) order must win, as in max_pool3d
    base = torch.randint(-3, 4, shape, generator=g).to(dtype).contiguous(memory_format=torch.channels_last)
    x1, x2 = base.clone().requires_grad_(), base.float().contiguous().requires_grad_()
    y = space_channel_max_pool(x1, kernel, stride, padding)
    ref = F.max_pool3d(x2.unsqueeze(1), kernel, stride, padding).squeeze(1)
    assert y is not None and y.dtype == dtype and y.is_contiguous(memory_format=torch.channels_last)
    assert torch.equal(y.float(), ref)
    dy = torch.randn(ref.shape, generator=g).to(dtype)
    (dx,) = torch.autograd.grad(y, x1, dy)
    (dx_ref,) = torch.autograd.grad(ref, x2, dy.float())
    assert dx.dtype == dtype and dx.is_contiguous(memory_format=torch.channels_last)
    assert torch.equal(dx != 0, dx_ref != 0)  # the same winners receive the gradient
    # overlapping windows add in another order
    torch.testing.assert_close(dx, dx_ref.to(dtype), rtol=1e-6 if dtype == torch.float32 else 8e-3, atol=1e-6)


@pytest.mark.parametrize("channels", [6, 16])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_space_channel_pool_propagates_nan_and_inf_as_max_pool3d(dtype, channels) -> None:
    x = torch.zeros(1, channels, 4, 4)
    x[0, 1, 1, 1] = float("nan")
    x[0, 1, 2, 2] = float("nan")  # two NaNs in one window: max_pool3d's gradient goes to the later one
    x[0, 4, 3, 0] = float("inf")
    x1 = x.to(dtype).contiguous(memory_format=torch.channels_last).requires_grad_()
    x2 = x.clone().requires_grad_()
    y = space_channel_max_pool(x1, (3, 3, 3), (2, 2, 2), (1, 1, 1))
    ref = F.max_pool3d(x2.unsqueeze(1), 3, 2, 1).squeeze(1)
    torch.testing.assert_close(y.float(), ref, equal_nan=True)
    assert y[0, 0, 1, 1].isnan() and y[0, 2, 1, 0] == float("inf")
    dy = torch.ones(ref.shape)
    torch.testing.assert_close(
        torch.autograd.grad(y, x1, dy.to(dtype))[0].float(), torch.autograd.grad(ref, x2, dy)[0]
    )


def test_space_channel_pool_leaves_other_layouts_dtypes_and_widths_to_the_caller() -> None:
    args = ((3, 3, 3), (2, 2, 2), (1, 1, 1))
    assert space_channel_max_pool(torch.randn(1, 8, 5, 5), *args) is None  # NCHW
    cl = torch.channels_last
    x = torch.randn(1, 8, 5, 5).double().contiguous(memory_format=cl)
    assert space_channel_max_pool(x, *args) is None
    assert space_channel_max_pool(torch.randn(1, 257, 3, 3).contiguous(memory_format=cl), *args) is None


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_the_agents_pool_uses_it_and_still_equals_max_pool3d(monkeypatch, dtype) -> None:
    pool = ChannelSpacePool((3, 3, 3), (2, 2, 2), (1, 1, 1))
    x = torch.randn(2, 16, 42, 42).to(dtype).contiguous(memory_format=torch.channels_last).requires_grad_()
    with (
        counted(monkeypatch, cpu_kernels._SpaceChannelMaxPool) as fused,
        counted(monkeypatch, cpu_kernels._ChannelMaxPool) as channel_only,
    ):
        y = pool(x)
    assert fused == [1] and channel_only == []
    x3 = x.detach().float().requires_grad_()
    ref = F.max_pool3d(x3.unsqueeze(1), (3, 3, 3), (2, 2, 2), (1, 1, 1)).squeeze(1)
    assert torch.equal(y.float(), ref)
    g = torch.randn(ref.shape).to(dtype)
    # the same winners; an input in several windows sums its gradients in another order (bf16: rounded once)
    torch.testing.assert_close(
        torch.autograd.grad(y, x, g)[0], torch.autograd.grad(ref, x3, g.float())[0].to(dtype)
    )


PROBE = (
    "import warnings, torch; warnings.simplefilter('always')\n"
    "from rm_policy import cpu_kernels\n"
    "from rm_policy.nets import RelationalBlock\n"
    "print('kernel', cpu_kernels.library() is not None)\n"
    "u = torch.randn(2, 8, 5, 5)\n"
    "print('finite', bool(torch.isfinite(RelationalBlock(8)(u)).all()))\n"
)


def run_probe(tmp_path, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", PROBE],
        env={**os.environ, "RM_CACHE_DIR": str(tmp_path), "OMP_NUM_THREADS": "1", **env},
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )


PORTABLE_PROBE = (
    "import torch\n"
    "from rm_policy import cpu_kernels\n"
    "print('lanes', cpu_kernels.library().rm_attention_lanes())\n"
    "worst = 0.0\n"
    "for b, n in ((3, 441), (2, 48), (3, 7)):\n"
    "    g = torch.Generator().manual_seed(n)\n"
    "    q, k, v = (torch.randn(b, n, 4, generator=g, dtype=torch.float64) for _ in range(3))\n"
    "    do = torch.randn(b, n, 4, generator=g, dtype=torch.float64)\n"
    "    ins = [t.float().requires_grad_() for t in (q, k, v)]\n"
    "    out = cpu_kernels.small_head_attention(*ins)\n"
    "    got = [out, *torch.autograd.grad(out, ins, do.float())]\n"
    "    ref_ins = [t.requires_grad_() for t in (q, k, v)]\n"
    "    ref = torch.softmax(ref_ins[0] @ ref_ins[1].transpose(1, 2), -1) @ ref_ins[2]\n"
    "    want = [ref, *torch.autograd.grad(ref, ref_ins, do)]\n"
    "    for x, y in zip(got, want):\n"
    "        x, y = x.detach(), y.detach()\n"
    "        worst = max(worst, float((x.double() - y).abs().max() / y.abs().max()))\n"
    "print('worst', worst)\n"
    "import torch.nn.functional as F\n"
    "pool = ((3, 3, 3), (2, 2, 2), (1, 1, 1))\n"
    "g = torch.Generator().manual_seed(0)\n"
    "same = True\n"
    "for dtype in (torch.float32, torch.bfloat16):\n"
    "    x = torch.randn(3, 16, 42, 42, generator=g).to(dtype)\n"
    "    x[0, 5, 7, 9] = float('nan')\n"
    "    x = x.contiguous(memory_format=torch.channels_last).requires_grad_()\n"
    "    y = cpu_kernels.space_channel_max_pool(x, *pool)\n"
    "    ref = F.max_pool3d(x.float().unsqueeze(1), *pool).squeeze(1)\n"
    "    same = same and torch.equal(y.float().nan_to_num(7.0), ref.nan_to_num(7.0))\n"
    "x = torch.randint(0, 256, (3, 4, 84, 84), dtype=torch.uint8, generator=g)\n"
    "x = x.contiguous(memory_format=torch.channels_last)\n"
    "conv = torch.nn.Conv2d(4, 16, 7, 2, 3).to(memory_format=torch.channels_last)\n"
    "y = cpu_kernels.conv_space_channel_max_pool(x, conv, conv.weight, pool)\n"
    "w64 = conv.weight.double()\n"
    "ref = F.max_pool3d(F.conv2d(x.double(), w64, conv.bias.double(), 2, 3).unsqueeze(1), *pool).squeeze(1)\n"
    "y_rel = float((y.double() - ref).abs().max() / ref.abs().max())\n"
    "dy = torch.relu(torch.randn(ref.shape, generator=g))\n"
    "got = torch.autograd.grad(y, conv.weight, dy)[0]\n"
    "want = torch.autograd.grad(ref, w64, dy.double())[0]\n"
    "rel = float((got.double() - want).abs().max() / want.abs().max())\n"
    "print('pools_equal', same, 'stem_rel', max(y_rel, rel))\n"
    "from rm_policy.nets import ResidualBlock\n"
    "res = 0.0\n"
    "for c, inner, size in ((8, 4, (21, 21)), (4, 8, (21, 21)), (8, 4, (2, 3)), (4, 8, (3, 2))):\n"
    "    torch.manual_seed(c)\n"
    "    block = ResidualBlock(c, inner).to(memory_format=torch.channels_last)\n"
    "    x = torch.randn(2, c, *size).contiguous(memory_format=torch.channels_last).requires_grad_()\n"
    "    y = cpu_kernels.residual_block(x, *block.body[1::2])\n"
    "    got = [y, *torch.autograd.grad(y.square().sum(), [x, *block.parameters()])]\n"
    "    ref = x + block.body(x)\n"
    "    want = [ref, *torch.autograd.grad(ref.square().sum(), [x, *block.parameters()])]\n"
    "    for a, r in zip(got, want):\n"
    "        res = max(res, float((a - r).abs().max() / r.abs().max()))\n"
    "print('residual_rel', res)\n"
    "gz = torch.randn(2, 16, 5, 6).contiguous(memory_format=torch.channels_last)\n"
    "wt = torch.randn(16, 4, 4, 4)\n"
    "got = cpu_kernels.conv_input_grad(gz, wt, (2, 4, 10, 12), [2, 2], [1, 1], [1, 1], 1)\n"
    "want = torch.ops.aten.convolution_backward(gz.double().contiguous(), torch.empty(2, 4, 10, 12, "
    "dtype=torch.float64), wt.double(), None, [2, 2], [1, 1], [1, 1], False, [0, 0], 1, [True, False, False])[0]\n"
    "print('input_grad_rel', float((got.double() - want).abs().max() / want.abs().max()))\n"
)


def _cpu_flags() -> set[str]:
    with open("/proc/cpuinfo") as f:
        line = next((line for line in f if line.startswith("flags")), "")
    return set(line.split(":", 1)[-1].split())


def _attention_lanes(flags: set[str]) -> int:
    """The attention's vector width the kernels pick for a CPU with these flags."""
    if "avx512f" in flags:
        return 16
    return 8 if {"avx2", "fma"} <= flags else 0


@pytest.mark.parametrize(
    "switched_off, removed",
    [("-mno-avx512f", {"avx512f"}), ("-mno-avx512f -mno-avx2", {"avx512f", "avx2"})],
    ids=["without-avx512", "without-avx2"],
)
def test_the_portable_kernels_match_the_references_too(tmp_path, switched_off, removed) -> None:
    """The kernels built for a smaller CPU (a compiler wrapper switches instruction sets off): the AVX2 path and
    the compiler's loops and vectors other CPUs run, for the attention, the 16-channel pool, the stem's weight
    gradient, the residual blocks and the reward network's first input gradient."""
    wrapper = tmp_path / "cc-smaller"
    wrapper.write_text(f'#!/bin/sh\nexec {os.environ.get("CC") or "cc"} "$@" {switched_off}\n')
    wrapper.chmod(0o755)
    done = subprocess.run(
        [sys.executable, "-c", PORTABLE_PROBE],
        env={**os.environ, "RM_CACHE_DIR": str(tmp_path), "CC": str(wrapper), "OMP_NUM_THREADS": "2"},
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    assert f"lanes {_attention_lanes(_cpu_flags() - removed)}" in done.stdout, done.stdout + done.stderr
    assert float(done.stdout.split("worst")[1].split()[0]) < 1e-5, done.stdout
    assert "pools_equal True" in done.stdout, done.stdout
    assert float(done.stdout.split("stem_rel")[1].split()[0]) < 1e-5, done.stdout
    assert float(done.stdout.split("residual_rel")[1].split()[0]) < 1e-4, done.stdout
    assert float(done.stdout.split("input_grad_rel")[1]) < 1e-5, done.stdout


def test_the_attention_is_built_in_the_widest_vectors_the_cpu_has() -> None:
    assert cpu_kernels.library().rm_attention_lanes() == _attention_lanes(_cpu_flags())


def test_without_a_compiler_one_warning_names_the_fix_and_the_block_still_works(tmp_path) -> None:
    done = run_probe(tmp_path, CC=str(tmp_path / "no-such-cc"))
    assert "kernel False" in done.stdout and "finite True" in done.stdout
    assert done.stderr.count("the C kernels could not be built") == 1, done.stderr
    assert "Install a C compiler" in done.stderr and "RM_CPU_KERNELS=off" in done.stderr
    assert not list(tmp_path.glob("kernels/*.so"))


def test_switched_off_it_is_neither_built_nor_warned_about(tmp_path) -> None:
    done = run_probe(tmp_path, RM_CPU_KERNELS="off")
    assert "kernel False" in done.stdout and "finite True" in done.stdout
    assert "C kernels" not in done.stderr
    assert not (tmp_path / "kernels").exists()


def test_it_is_built_once_into_the_cache(tmp_path) -> None:
    first = run_probe(tmp_path)
    assert "kernel True" in first.stdout, first.stderr
    (built,) = tmp_path.glob("kernels/cpu_kernels-*.so")
    stamp = built.stat().st_mtime_ns
    assert "kernel True" in run_probe(tmp_path).stdout
    assert built.stat().st_mtime_ns == stamp and len(list(tmp_path.glob("kernels/*"))) == 1


# ------------------------------------------------------------------------------- convolution + (channel, space) pool

AGENTS_POOL = ((3, 3, 3), (2, 2, 2), (1, 1, 1))


def conv_pool_case(b, ci, h, cz, k, stride, padding, seed):
    g = torch.Generator().manual_seed(seed)
    x = torch.randint(0, 256, (b, ci, h, h), dtype=torch.uint8, generator=g)
    x = x.contiguous(memory_format=torch.channels_last)
    torch.manual_seed(seed)
    conv = torch.nn.Conv2d(ci, cz, k, stride, padding).to(memory_format=torch.channels_last)
    return x, conv


@pytest.mark.parametrize(
    ("b", "ci", "h", "cz", "k", "stride", "padding", "pool"),
    [
        (3, 4, 84, 16, 7, 2, 3, AGENTS_POOL),  # the agents' stem (the kernel's fixed-size path)
        # the stem kernel's own convolution on rows of 23 (a partial block), then with another channel window
        (2, 3, 23, 16, 5, 1, 2, AGENTS_POOL),
        (2, 4, 19, 16, 3, 2, 1, ((2, 3, 3), (1, 2, 2), (0, 1, 1))),
        (2, 3, 20, 6, 5, 1, 2, AGENTS_POOL),
        (2, 2, 17, 5, 3, 2, 0, ((2, 3, 3), (1, 2, 2), (0, 1, 1))),
    ],
)
def test_conv_pool_equals_the_convolution_then_max_pool3d(b, ci, h, cz, k, stride, padding, pool) -> None:
    x, conv = conv_pool_case(b, ci, h, cz, k, stride, padding, seed=h)
    y = cpu_kernels.conv_space_channel_max_pool(x, conv, conv.weight, pool)
    assert y is not None and y.is_contiguous(memory_format=torch.channels_last)
    if cz == cpu_kernels.STEM_CHANNELS:  # the kernel's own convolution: against float64, to its rounding
        w64, b64 = conv.weight.double(), conv.bias.double()
        z = F.conv2d(x.double(), w64, b64, stride, padding)
        ref = F.max_pool3d(z.unsqueeze(1), *pool).squeeze(1)
        torch.testing.assert_close(y, ref.float(), rtol=2e-6, atol=2e-5)
        params = (w64, b64)
    else:  # PyTorch's convolution, then the pool: the same z, the same winners
        z = F.conv2d(x.float(), conv.weight, conv.bias, stride, padding)
        ref = F.max_pool3d(z.unsqueeze(1), *pool).squeeze(1)
        assert torch.equal(y, ref)
        params = (conv.weight, conv.bias)
    dy = torch.relu(torch.randn(ref.shape, generator=torch.Generator().manual_seed(1)))  # half of it zero
    got = torch.autograd.grad(y, (conv.weight, conv.bias), dy)
    want = [g.float() for g in torch.autograd.grad(ref, params, dy.to(ref.dtype))]
    for name, g, w in zip(("weight", "bias"), got, want, strict=True):
        assert g.dtype == torch.float32 and g.shape == w.shape, name
        torch.testing.assert_close(g, w, rtol=1e-5, atol=1e-4, msg=lambda m, name=name: f"d{name}: {m}")


def test_conv_pool_under_bf16_autocast_sums_the_gradient_in_float32() -> None:
    """Under autocast the convolution runs in bf16 as PyTorch's would; the weight gradient is summed in float32
    from the bf16 output gradient (the composed layers round the convolution's gradient to bf16 first)."""
    x, conv = conv_pool_case(4, 4, 84, 16, 7, 2, 3, seed=5)
    pool = ChannelSpacePool(*AGENTS_POOL)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = cpu_kernels.conv_space_channel_max_pool(x, conv, conv.weight, AGENTS_POOL)
        ref = pool(conv(x.to(torch.bfloat16)))
    assert y.dtype == torch.bfloat16 and torch.equal(y, ref)
    dy = torch.relu(torch.randn(ref.shape, generator=torch.Generator().manual_seed(2))).to(torch.bfloat16)
    got = torch.autograd.grad(y, conv.weight, dy)[0]
    want = torch.autograd.grad(ref, conv.weight, dy)[0]
    assert got.dtype == torch.float32
    cos = F.cosine_similarity(got.flatten(), want.flatten(), dim=0)
    assert cos > 0.99999 and (got - want).norm() / want.norm() < 1e-2, (
        float(cos),
        float((got - want).norm()),
    )


def test_conv_pool_gives_the_same_bits_on_one_or_two_threads() -> None:
    x, conv = conv_pool_case(20, 4, 84, 16, 7, 2, 3, seed=6)  # 20 samples: three partial-sum blocks
    threads = torch.get_num_threads()
    results = []
    try:
        for t in (1, 2):
            torch.set_num_threads(t)
            y = cpu_kernels.conv_space_channel_max_pool(x, conv, conv.weight, AGENTS_POOL)
            results.append((y, *torch.autograd.grad(y.sum(), (conv.weight, conv.bias))))
    finally:
        torch.set_num_threads(threads)
    assert all(torch.equal(a, b) for a, b in zip(*results, strict=True))


def test_conv_pool_leaves_other_inputs_and_layers_to_the_caller() -> None:
    x, conv = conv_pool_case(1, 4, 84, 16, 7, 2, 3, seed=7)
    assert cpu_kernels.conv_space_channel_max_pool(x.float(), conv, conv.weight, AGENTS_POOL) is None
    wide = torch.nn.Conv2d(8, 16, 7, 2, 3)  # 7 x 8 = 56 floats per kernel row
    x8 = torch.zeros(1, 8, 84, 84, dtype=torch.uint8)
    assert cpu_kernels.conv_space_channel_max_pool(x8, wide, wide.weight, AGENTS_POOL) is None
    dilated = torch.nn.Conv2d(4, 16, 3, 2, 2, dilation=2)
    assert cpu_kernels.conv_space_channel_max_pool(x, dilated, dilated.weight, AGENTS_POOL) is None
    y = cpu_kernels.conv_space_channel_max_pool(x, conv, conv.weight, AGENTS_POOL)
    with pytest.raises(RuntimeError, match="differentiable once"):
        torch.autograd.grad(y.sum(), conv.weight, create_graph=True)


@pytest.mark.parametrize("relational", [False, True])
@pytest.mark.parametrize("bf16", [False, True])
def test_the_agents_stack_uses_it_with_the_same_values_and_gradients(monkeypatch, relational, bf16) -> None:
    from rm_policy.nets import AgentStack

    torch.manual_seed(0)
    stack = AgentStack(4, relational=relational).to(memory_format=torch.channels_last)
    x = torch.randint(0, 256, (6, 4, 84, 84), dtype=torch.uint8, generator=torch.Generator().manual_seed(3))
    calls = []
    fused = cpu_kernels.conv_space_channel_max_pool

    def counting(*args, **kwargs):
        calls.append(1)
        return fused(*args, **kwargs)

    def run(use_it: bool):
        monkeypatch.setattr(
            cpu_kernels, "conv_space_channel_max_pool", counting if use_it else lambda *a: None
        )
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            out = stack(x)
        grads = torch.autograd.grad(out.float().square().sum(), list(stack.parameters()))
        return out, grads

    out_fused, g_fused = run(True)
    assert calls, "AgentStack did not take the fused convolution + pool"
    out_plain, g_plain = run(False)
    if bf16:  # PyTorch's bf16 convolution in both
        assert torch.equal(out_fused, out_plain)
    else:  # the kernel's own float32 convolution: another order of the same sums
        torch.testing.assert_close(out_fused, out_plain, rtol=1e-5, atol=1e-5)
    for (name, _), a, b in zip(stack.named_parameters(), g_fused, g_plain, strict=True):
        if name.startswith("convs.0.") and bf16:  # float32 sums against bf16-rounded ones
            assert F.cosine_similarity(a.flatten(), b.flatten(), dim=0) > 0.9999, name
        else:
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5, msg=lambda m, name=name: f"{name}: {m}")


def residual_case(
    b: int, c: int, inner: int, seed: int, size: tuple[int, int] = (21, 21)
) -> tuple[ResidualBlock, torch.Tensor]:
    """A bottleneck block with random biases (zero at initialisation) and a channels_last input."""
    torch.manual_seed(seed)
    block = ResidualBlock(c, inner).to(memory_format=torch.channels_last)
    for conv in block.body[1::2]:
        torch.nn.init.normal_(conv.bias)
    x = torch.randn(b, c, *size).contiguous(memory_format=torch.channels_last).requires_grad_()
    return block, x


def composed(block: ResidualBlock, x: torch.Tensor) -> torch.Tensor:
    return x + block.body(x)


@pytest.mark.parametrize(
    ("b", "c", "inner", "size"),
    [
        (1, 8, 4, (21, 21)),
        (10, 8, 4, (21, 21)),
        (3, 4, 8, (21, 21)),
        (2, 5, 3, (21, 21)),
        (2, 8, 4, (4, 6)),
        (2, 4, 8, (4, 6)),
        (2, 8, 4, (3, 1)),
        (2, 4, 8, (1, 3)),
        (4, 8, 4, (1, 1)),
        (4, 4, 8, (1, 1)),
        (3, 8, 4, (5, 2)),
        (3, 4, 8, (2, 5)),
    ],
)
def test_residual_block_equals_the_composed_layers_in_float64(b, c, inner, size) -> None:
    """The agents' two sizes (C, I) = (8, 4) and (4, 8), in vectors (two pixels of a row at a time: rows of odd
    and even width, one pixel, one column), and another, in loops: the values and every gradient (input, weights,
    biases) against the seven PyTorch operators in float64."""
    block, x = residual_case(b, c, inner, seed=c * inner + size[1], size=size)
    convs = block.body[1], block.body[3], block.body[5]
    params = list(block.parameters())
    gy = torch.randn(x.shape).contiguous(memory_format=torch.channels_last)
    y = cpu_kernels.residual_block(x, *convs)
    assert y.is_contiguous(memory_format=torch.channels_last)
    got = [y, *torch.autograd.grad(y, [x, *params], gy)]
    ref_block = ResidualBlock(c, inner).double()
    ref_block.load_state_dict(block.state_dict())
    x64 = x.detach().double().requires_grad_()
    ref = composed(ref_block, x64)
    want = [ref, *torch.autograd.grad(ref, [x64, *ref_block.parameters()], gy.double())]
    names = ["y", "x"] + [name for name, _ in block.named_parameters()]
    for name, a, r in zip(names, got, want, strict=True):
        assert a.shape == r.shape, name
        a, r = a.detach().double(), r.detach()
        assert float((a - r).abs().max() / r.abs().max().clamp_min(1e-30)) < 1e-5, name


def test_residual_block_propagates_nan_as_the_relus_do() -> None:
    block, x = residual_case(2, 8, 4, seed=1)
    x = x.detach().clone()
    x[0, 3, 10, 10] = float("nan")
    x[1, 2, 0, 0] = -float("inf")
    y = cpu_kernels.residual_block(x, block.body[1], block.body[3], block.body[5])
    ref = composed(block, x).detach()
    assert torch.equal(y.isnan(), ref.isnan()) and y[0].isnan().any()
    torch.testing.assert_close(y.nan_to_num(7.0), ref.nan_to_num(7.0), rtol=1e-5, atol=1e-5)


def test_residual_block_gives_the_same_bits_on_one_or_two_threads() -> None:
    block, x = residual_case(20, 4, 8, seed=2)  # 20 samples: three partial-sum blocks
    threads = torch.get_num_threads()
    results = []
    try:
        for t in (1, 2):
            torch.set_num_threads(t)
            y = cpu_kernels.residual_block(x, block.body[1], block.body[3], block.body[5])
            results.append((y, *torch.autograd.grad(y.square().sum(), [x, *block.parameters()])))
    finally:
        torch.set_num_threads(threads)
    assert all(torch.equal(a, b) for a, b in zip(*results, strict=True))


def test_residual_block_leaves_other_inputs_and_blocks_to_the_caller() -> None:
    block, x = residual_case(1, 8, 4, seed=3)
    convs = block.body[1], block.body[3], block.body[5]
    assert cpu_kernels.residual_block(x.double(), *convs) is None
    assert cpu_kernels.residual_block(x.contiguous(), *convs) is None  # NCHW
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert cpu_kernels.residual_block(x, *convs) is None
    impala = ResidualBlock(8, 8, kernel_sizes=(3, 3))
    assert cpu_kernels.residual_block(x, impala.body[1], impala.body[3], impala.body[3]) is None
    unbiased = torch.nn.Conv2d(8, 4, 1, bias=False)
    assert cpu_kernels.residual_block(x, unbiased, *convs[1:]) is None
    wide, wx = residual_case(1, 32, 4, seed=4)
    assert cpu_kernels.residual_block(wx, wide.body[1], wide.body[3], wide.body[5]) is None
    y = cpu_kernels.residual_block(x, *convs)
    with pytest.raises(RuntimeError, match="differentiable once"):
        torch.autograd.grad(y.sum(), x, create_graph=True)


def test_the_residual_block_module_uses_it_unless_hooked(monkeypatch) -> None:
    block, x = residual_case(3, 8, 4, seed=5)
    with counted(monkeypatch, cpu_kernels._ResidualBlock) as calls:
        y = block(x)
        assert calls == [1]
        seen = []
        handle = block.body[3].register_forward_hook(lambda *a: seen.append(1))
        hooked = block(x)
        handle.remove()
    assert calls == [1] and seen == [1]  # a hook on an inner convolution sees it called
    torch.testing.assert_close(y, hooked, rtol=1e-5, atol=1e-5)


def relational_case(b: int, c: int, h: int, w: int, seed: int) -> tuple[RelationalBlock, torch.Tensor]:
    """A fused relational block with random biases and a channels_last input."""
    torch.manual_seed(seed)
    block = RelationalBlock(c, fused=True)
    for conv in (block.q, block.k, block.v, block.e):
        torch.nn.init.normal_(conv.bias)
    u = torch.randn(b, c, h, w).contiguous(memory_format=torch.channels_last).requires_grad_()
    return block, u


@pytest.mark.parametrize(("b", "c", "h", "w"), [(1, 8, 21, 21), (10, 8, 21, 21), (3, 6, 5, 7), (2, 8, 3, 3)])
def test_the_whole_relational_block_equals_the_explicit_block_in_float64(b, c, h, w) -> None:
    """The agents' size (8 channels, d = 4, 21 x 21) and others (d = 3; fewer positions than a vector): the values
    and every gradient (input, the four projections' weights and biases) against the explicit softmax in float64."""
    block, u = relational_case(b, c, h, w, seed=b + c)
    convs = block.q, block.k, block.v, block.e
    dy = torch.randn(u.shape).contiguous(memory_format=torch.channels_last)
    y = cpu_kernels.relational_block(u, *convs)
    assert y.is_contiguous(memory_format=torch.channels_last)
    got = [y, *torch.autograd.grad(y, [u, *block.parameters()], dy)]
    ref_block = RelationalBlock(c, fused=False).double()
    ref_block.load_state_dict(block.state_dict())
    u64 = u.detach().double().requires_grad_()
    ref = ref_block(u64)
    want = [ref, *torch.autograd.grad(ref, [u64, *ref_block.parameters()], dy.double())]
    names = ["y", "u"] + [name for name, _ in block.named_parameters()]
    scale = {name: r.detach().abs().max() for name, r in zip(names, want, strict=True)}
    # k's bias adds q_i . b_k to a whole row of logits, which the softmax ignores: its gradient is 0 up to the
    # rounding of its sums, measured on the scale of k's weight gradient
    scale["k.bias"] = scale["k.weight"]
    for name, a, r in zip(names, got, want, strict=True):
        assert a.shape == r.shape, name
        a, r = a.detach().double(), r.detach()
        assert float((a - r).abs().max() / scale[name]) < 1e-5, name


def test_the_whole_relational_block_gives_the_same_bits_on_one_or_two_threads() -> None:
    block, u = relational_case(20, 8, 21, 21, seed=8)  # 20 samples: three partial-sum blocks
    convs = block.q, block.k, block.v, block.e
    threads = torch.get_num_threads()
    results = []
    try:
        for t in (1, 2):
            torch.set_num_threads(t)
            y = cpu_kernels.relational_block(u, *convs)
            results.append((y, *torch.autograd.grad(y.square().sum(), [u, *block.parameters()])))
    finally:
        torch.set_num_threads(threads)
    assert all(torch.equal(a, b) for a, b in zip(*results, strict=True))


def test_the_whole_relational_block_leaves_other_inputs_to_the_caller() -> None:
    block, u = relational_case(1, 8, 5, 5, seed=9)
    convs = block.q, block.k, block.v, block.e
    assert cpu_kernels.relational_block(u.double(), *convs) is None
    assert cpu_kernels.relational_block(u.contiguous(), *convs) is None  # NCHW
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert cpu_kernels.relational_block(u, *convs) is None
    unbiased = torch.nn.Conv2d(8, 4, 1, bias=False)
    assert cpu_kernels.relational_block(u, unbiased, *convs[1:]) is None
    wide, wu = relational_case(1, 32, 5, 5, seed=10)
    assert cpu_kernels.relational_block(wu, wide.q, wide.k, wide.v, wide.e) is None
    y = cpu_kernels.relational_block(u, *convs)
    with pytest.raises(RuntimeError, match="differentiable once"):
        torch.autograd.grad(y.sum(), u, create_graph=True)


def test_a_hook_on_a_projection_sees_it_called_and_one_on_the_block_keeps_the_kernel(monkeypatch) -> None:
    """The attention maps' capture hooks the block itself (its input): the kernel still runs. A hook on q, k, v or
    e must see that module called: the block then composes its layers."""
    block, u = relational_case(2, 8, 7, 7, seed=11)
    inputs, seen = [], []
    with counted(monkeypatch, cpu_kernels._RelationalBlock) as calls:
        handle = block.register_forward_pre_hook(lambda module, args: inputs.append(args[0]))
        y = block(u)
        handle.remove()
        assert calls == [1] and inputs[0] is u
        handle = block.k.register_forward_hook(lambda *a: seen.append(1))
        hooked = block(u)
        handle.remove()
    assert calls == [1] and seen == [1]
    torch.testing.assert_close(y, hooked, rtol=1e-5, atol=1e-5)


def _kernel_calls():
    """Each kernel wrapper on a small case: ``(name, a function of no arguments calling it)``."""
    block, x = residual_case(2, 8, 4, seed=21)
    rel, u = relational_case(2, 8, 5, 5, seed=22)
    pixels, stem = conv_pool_case(2, 4, 20, 6, 5, 1, 2, seed=23)
    q, k, v = inputs(2, 30, 4, seed=24)
    z = torch.randn(2, 16, 9, 9).contiguous(memory_format=torch.channels_last).requires_grad_()
    return [
        ("residual_block", lambda: cpu_kernels.residual_block(x, *block.body[1::2])),
        ("relational_block", lambda: cpu_kernels.relational_block(u, rel.q, rel.k, rel.v, rel.e)),
        (
            "conv_pool",
            lambda: cpu_kernels.conv_space_channel_max_pool(pixels, stem, stem.weight, AGENTS_POOL),
        ),
        ("attention", lambda: small_head_attention(q, k, v)),
        ("space_channel_pool", lambda: space_channel_max_pool(z, *AGENTS_POOL)),
        ("channel_pool", lambda: channel_max_pool(z, 3, 2, 1)),
    ]


@pytest.mark.parametrize("mode", [torch.no_grad, torch.inference_mode])
def test_without_gradients_the_kernels_give_the_same_bits_and_no_graph(monkeypatch, mode) -> None:
    functions = [value for value in vars(cpu_kernels).values() if isinstance(value, type)]
    functions = [
        f for f in functions if issubclass(f, torch.autograd.Function) and f is not torch.autograd.Function
    ]
    nodes: list[str] = []
    for function in functions:  # an autograd node made is counted; the kernel still runs
        real = function.apply
        monkeypatch.setattr(
            function, "apply", lambda *a, real=real, f=function: nodes.append(f.__name__) or real(*a)
        )
    for name, call in _kernel_calls():
        with_graph = call()
        assert with_graph.grad_fn is not None, name
        nodes.clear()
        with mode():
            alone = call()
        assert nodes == [], name
        assert alone is not None and alone.grad_fn is None, name
        assert torch.equal(alone, with_graph.detach()), name


def test_the_convolutions_checks_are_kept_per_modules_and_hold_them_weakly() -> None:
    import gc
    import weakref

    block, x = residual_case(1, 8, 4, seed=25)
    c1, c2, c3 = block.body[1::2]
    assert cpu_kernels.residual_block(x, c1, c2, c3) is not None
    assert cpu_kernels.residual_block(x, c1, c2, c2) is None  # the same first convolution, another block
    assert cpu_kernels.residual_block(x, c1, c2, c3) is not None
    gone = weakref.ref(c1)
    del block, c1, c2, c3
    gc.collect()
    assert gone() is None


def test_another_build_runs_inside_using_and_the_current_one_after_it() -> None:
    """A benchmark's second build of the kernels (here of the same source) computes the same values inside
    ``using``, and the module's own build is back afterwards."""
    current = cpu_kernels.library()
    other = cpu_kernels.build_other(cpu_kernels.SOURCE)
    assert other is not current
    q, k, v = inputs(2, 49, 4, seed=6)
    want = small_head_attention(q, k, v)
    with cpu_kernels.using(other):
        assert cpu_kernels.library() is other
        got = small_head_attention(q, k, v)
    assert cpu_kernels.library() is current
    assert torch.equal(got, want)


# --------------------------------------------------------------- the input gradient of a 4x4 stride-2 convolution


def _input_grad_case(b, o, h, w, seed):
    g = torch.Generator().manual_seed(seed)
    gz = torch.randn(b, o, h // 2, w // 2, generator=g).contiguous(memory_format=torch.channels_last)
    weight = torch.randn(o, 4, 4, 4, generator=g)
    return gz, weight


def _pytorch_input_grad(gz, weight, shape):
    """PyTorch's input gradient in float64 (NCHW: oneDNN takes no float64)."""
    x = torch.empty(shape, dtype=torch.float64)
    return torch.ops.aten.convolution_backward(
        gz.double().contiguous(), x, weight.double(), None, [2, 2], [1, 1], [1, 1], False, [0, 0], 1,
        [True, False, False],
    )[0]  # fmt: skip


@pytest.mark.parametrize(("b", "o", "h", "w"), [(3, 16, 84, 84), (2, 3, 6, 10), (1, 64, 4, 2), (5, 1, 2, 2)])
def test_the_4x4_stride_2_input_gradient_equals_pytorchs(b, o, h, w) -> None:
    gz, weight = _input_grad_case(b, o, h, w, seed=o)
    got = cpu_kernels.conv_input_grad(gz, weight, (b, 4, h, w), [2, 2], [1, 1], [1, 1], 1)
    assert got is not None and got.is_contiguous(memory_format=torch.channels_last)
    want = _pytorch_input_grad(gz, weight, (b, 4, h, w))
    assert float((got.double() - want).abs().max() / want.abs().max()) < 1e-5


def test_the_4x4_stride_2_input_gradient_leaves_other_convolutions_to_pytorch() -> None:
    gz, weight = _input_grad_case(2, 16, 12, 12, seed=0)
    conv = ([2, 2], [1, 1], [1, 1], 1)
    assert cpu_kernels.conv_input_grad(gz, weight, (2, 4, 12, 12), *conv) is not None
    assert cpu_kernels.conv_input_grad(gz, weight, (2, 4, 13, 12), *conv) is None  # odd size
    assert cpu_kernels.conv_input_grad(gz, weight, (2, 4, 12, 12), [1, 1], [1, 1], [1, 1], 1) is None
    assert cpu_kernels.conv_input_grad(gz, weight, (2, 4, 12, 12), [2, 2], [0, 0], [1, 1], 1) is None
    assert cpu_kernels.conv_input_grad(gz.contiguous(), weight, (2, 4, 12, 12), *conv) is None  # NCHW
    assert cpu_kernels.conv_input_grad(gz.double(), weight.double(), (2, 4, 12, 12), *conv) is None
    three = torch.randn(16, 3, 4, 4)
    assert cpu_kernels.conv_input_grad(gz, three, (2, 3, 12, 12), *conv) is None  # 3 input channels
    wide, wide_w = _input_grad_case(1, 65, 4, 4, seed=1)
    assert cpu_kernels.conv_input_grad(wide, wide_w, (1, 4, 4, 4), *conv) is None  # over 64 output channels


def test_the_gradient_penalty_takes_the_input_gradient_kernel_on_channels_last_stacks(monkeypatch) -> None:
    from rm_discriminator.core.gail import gradient_penalty
    from rm_discriminator.core.reward_net import Discriminator

    calls = []
    real = cpu_kernels.conv_input_grad
    monkeypatch.setattr(
        cpu_kernels, "conv_input_grad", lambda *a: calls.append(real(*a) is not None) or real(*a)
    )
    torch.manual_seed(0)
    disc = Discriminator(4, relational=False).to(memory_format=torch.channels_last)
    stacks = torch.randint(0, 256, (2, 3, 4, 84, 84), dtype=torch.uint8).contiguous()
    agent, expert = (s.contiguous(memory_format=torch.channels_last) for s in stacks)
    gradient_penalty(disc, expert, agent, generator=torch.Generator().manual_seed(1))
    assert calls[-1] is True and calls.count(True) == 1  # the first layer's; the others are not 4-channel
