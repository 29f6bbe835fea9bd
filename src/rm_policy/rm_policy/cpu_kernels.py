"""CPU kernels for the agents' perception stack, in C (``cpu_kernels.c``), built on first use.

- :func:`small_head_attention`: the relational blocks attend over N = 441 positions with 4-channel queries.
  PyTorch's flash kernel tiles over the head dimension and spends most of its time around its tiny matrix products
  there; the C kernel loops over the positions instead (vectorised by the compiler; for 4 channels on a CPU with
  AVX-512, or AVX2 and FMA, written with its intrinsics) and is 4-8x faster forward + backward
  (``python bench/cpu_kernels.py``).
  float32, single-head, unscaled (the paper's block has no 1/sqrt(d)), and, like the flash kernel, differentiable
  once: a network whose gradient is differentiated again (the reward network's gradient penalty) uses the explicit
  softmax.
- :func:`channel_max_pool`: the channel half of the paper's MaxPool3D on a channels_last tensor, float32 or
  bfloat16, with max-pooling's gradient (to the first maximum of each window).
- :func:`space_channel_max_pool`: the whole MaxPool3D (spatial window, then channel window) in one pass over a
  float32 or bfloat16 channels_last tensor (16 channels, the agents' first pool, held in one vector per pixel),
  and its gradient written in one pass: forward + backward 1.0-1.4x (float32) and 1.8-2.6x (bfloat16) faster than a
  spatial ``max_pool2d`` followed by the channel pool, whose backward fills and scatters the large input gradient
  twice (``python bench/cpu_kernels.py``).
- :func:`conv_space_channel_max_pool`: a convolution of uint8 pixels followed by that pool (the agents' 7x7 stem and
  first pool). In float32 at 16 output channels the forward is one pass per sample (the convolution kept in the
  cache for the pool: 1.8x oneDNN's convolution then the pool); the backward gives the weight and bias gradients
  straight from the pool's output gradient and winners, without the convolution's mostly-zero output gradient:
  2.5x faster than the pool's backward followed by PyTorch's weight-gradient kernel.
- :func:`residual_block`: the paper's pre-activation bottleneck block (ReLU, 1x1, ReLU, 3x3, ReLU, 1x1, plus the
  skip) in one pass per sample, forward and backward, float32 channels_last: 1.5-2x faster forward + backward than
  PyTorch's seven operators at the agents' 4 and 8 channels (``python bench/cpu_kernels.py``).
- :func:`relational_block`: the whole relational block (the q, k, v, e projections, the attention and the skip) in
  the attention kernel's pass over each sample, float32 channels_last.

The kernel is compiled with the system C compiler (``$CC`` or ``cc``, ``-O3 -march=native``) into
``$RM_CACHE_DIR/kernels/`` the first time a process needs it (under a second), keyed by the source, the flags,
the compiler and the CPU, and loaded with ctypes. Without a compiler, or with ``RM_CPU_KERNELS=off``, the
functions return None and the callers use PyTorch's operators (a warning says why, once per process). The batch is
split over ``torch.get_num_threads()`` OpenMP threads of PyTorch's own runtime, so the kernels and PyTorch's
operators share one thread pool.
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import math
import os
import platform
import shutil
import subprocess
import tempfile
import threading
import warnings
import weakref
from collections.abc import Iterator
from pathlib import Path

import torch
import torch.nn.functional as F
from torch.utils._python_dispatch import _get_current_dispatch_mode

from rm_sim.demos.defaults import cache_root

SOURCE = Path(__file__).with_name("cpu_kernels.c")
CFLAGS = (
    "-O3",
    "-march=native",
    "-fopenmp",
    "-fno-math-errno",
    "-fno-trapping-math",
    "-fassociative-math",
    "-fno-signed-zeros",
    "-shared",
    "-fPIC",
)
"""Compiler flags: vectorised for this CPU, OpenMP (the process's runtime: PyTorch's libgomp.so.1, loaded before);
float sums may be reordered (as any BLAS does); no fast-math mode."""
ENV = "RM_CPU_KERNELS"
"""``auto`` (default): build and use the kernels on CPU; ``off``: always use PyTorch's operators."""

_lock = threading.Lock()
_state: dict[str, object] = {}


def _cpu_fingerprint() -> str:
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            flags = next((line for line in f if line.startswith(("flags", "Features"))), "")
    except OSError:
        flags = ""
    return platform.machine() + " " + flags


def _build(cc: str, source: Path = SOURCE) -> Path:
    """Compile ``source`` into the cache (atomically: another process may build the same file) and return it."""
    version = subprocess.run([cc, "--version"], capture_output=True, text=True, check=False).stdout
    key = hashlib.sha256(
        "\0".join([source.read_text(), " ".join(CFLAGS), version, _cpu_fingerprint()]).encode()
    ).hexdigest()[:16]
    out = cache_root() / "kernels" / f"cpu_kernels-{key}.so"
    if out.exists():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=out.parent)
    os.close(fd)
    try:
        done = subprocess.run(
            [cc, *CFLAGS, "-o", tmp, str(source), "-lm"], capture_output=True, text=True, check=False
        )
        if done.returncode != 0:
            raise RuntimeError(f"{cc} failed: {done.stderr.strip()[-400:]}")
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return out


def _compiler() -> str:
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        raise RuntimeError("no C compiler found (cc, gcc, or $CC)")
    return cc


def _load() -> ctypes.CDLL | None:
    if os.environ.get(ENV, "auto") == "off":
        return None
    try:
        lib = _declared(ctypes.CDLL(str(_build(_compiler()))))
    except (OSError, RuntimeError) as exc:
        warnings.warn(
            f"the C kernels could not be built ({exc}); the agents' blocks and pools use PyTorch's operators "
            "instead, a PPO minibatch 2-3x slower on CPU in float32. Install a C compiler (e.g. "
            f"`apt-get install gcc`) to build them, or set {ENV}=off to silence this",
            RuntimeWarning,
            stacklevel=3,
        )
        return None
    return lib


def _declared(lib: ctypes.CDLL) -> ctypes.CDLL:
    """``lib`` with the argument and result types of every kernel set."""
    f, i64 = ctypes.c_void_p, ctypes.c_int64
    lib.rm_attention_forward.argtypes = [f] * 5 + [i64] * 4 + [ctypes.c_int]
    lib.rm_attention_backward.argtypes = [f] * 9 + [i64] * 4 + [ctypes.c_int]
    lib.rm_attention_forward.restype = lib.rm_attention_backward.restype = ctypes.c_int
    lib.rm_conv_pool_weight_grad.argtypes = [f] * 5 + [i64] * 11 + [ctypes.c_int] * 2
    lib.rm_conv_pool_weight_grad.restype = ctypes.c_int
    lib.rm_conv_pool_forward.argtypes = [f] * 5 + [i64] * 22 + [ctypes.c_int]
    lib.rm_conv_pool_forward.restype = ctypes.c_int
    lib.rm_attention_lanes.argtypes = []
    lib.rm_attention_lanes.restype = ctypes.c_int
    lib.rm_channel_pool_forward.argtypes = [f] * 3 + [i64] * 6 + [ctypes.c_int] * 2
    lib.rm_channel_pool_forward.restype = None
    lib.rm_channel_pool_backward.argtypes = [f] * 3 + [i64] * 3 + [ctypes.c_int] * 2
    lib.rm_channel_pool_backward.restype = ctypes.c_int
    lib.rm_space_channel_pool_forward.argtypes = [f] * 3 + [i64] * 16 + [ctypes.c_int] * 2
    lib.rm_space_channel_pool_forward.restype = ctypes.c_int
    lib.rm_space_channel_pool_backward.argtypes = [f] * 3 + [i64] * 3 + [ctypes.c_int] * 2
    lib.rm_space_channel_pool_backward.restype = ctypes.c_int
    lib.rm_residual_forward.argtypes = [f] * 10 + [i64] * 5 + [ctypes.c_int]
    lib.rm_residual_backward.argtypes = [f] * 14 + [i64] * 5 + [ctypes.c_int]
    lib.rm_residual_forward.restype = lib.rm_residual_backward.restype = ctypes.c_int
    lib.rm_relational_forward.argtypes = [f] * 12 + [i64] * 5 + [ctypes.c_int]
    lib.rm_relational_backward.argtypes = [f] * 20 + [i64] * 5 + [ctypes.c_int]
    lib.rm_relational_forward.restype = lib.rm_relational_backward.restype = ctypes.c_int
    if hasattr(lib, "rm_conv4s2_input_grad"):  # (a benchmark's older build may not have it)
        lib.rm_conv4s2_input_grad.argtypes = [f] * 3 + [i64] * 4 + [ctypes.c_int]
        lib.rm_conv4s2_input_grad.restype = ctypes.c_int
    return lib


def library() -> ctypes.CDLL | None:
    """The loaded kernels, or None where they cannot be built or are switched off (decided once per process)."""
    with _lock:
        if "lib" not in _state:
            _state["lib"] = _load()
        return _state["lib"]  # type: ignore[return-value]


def build_other(source: Path) -> ctypes.CDLL:
    """The kernels compiled from another copy of ``cpu_kernels.c`` (a benchmark's older revision), with this
    module's flags and declarations; RuntimeError when it does not compile, AttributeError when it lacks a kernel
    this module declares."""
    return _declared(ctypes.CDLL(str(_build(_compiler(), Path(source)))))


@contextlib.contextmanager
def using(lib: ctypes.CDLL) -> Iterator[None]:
    """Inside the ``with``, this module's functions run ``lib``'s kernels (a benchmark comparing two builds in
    one process; not thread-safe against other callers)."""
    current = library()
    with _lock:
        _state["lib"] = lib
    try:
        yield
    finally:
        with _lock:
            _state["lib"] = current


GRAIN = 32768
"""Elements below which a kernel call runs on the calling thread alone (PyTorch's own grain size for its
parallel loops): a parallel region for a batch-1 action costs more than the work, and each thread that starts
one gets an OpenMP team of its own."""


def _threads(rows: int, elements: int) -> int:
    """Threads for a call over ``rows`` independent rows holding ``elements`` values in all."""
    if elements < GRAIN:
        return 1
    return max(1, min(torch.get_num_threads(), rows))


POSITION_PADDING = 16
"""The rows of k^T and v^T (and of their gradients) the attention kernel reads are padded with zeros to a multiple
of this many positions (one AVX-512 vector of float32)."""


def _padded(n: int) -> int:
    return -(-n // POSITION_PADDING) * POSITION_PADDING


def _transposed(x: torch.Tensor) -> torch.Tensor:
    """``x (B, N, d) -> x^T (B, d, NP)``, NP = N padded with zeros to a multiple of :data:`POSITION_PADDING`."""
    b, n, d = x.shape
    xt = x.new_empty(b, d, _padded(n))
    xt[:, :, :n] = x.transpose(1, 2)
    xt[:, :, n:] = 0.0
    return xt


def _run(fn, pointers: tuple[int, ...], batch: int, n: int, d: int) -> None:
    """``fn(*pointers, batch, n, NP, d, threads)``: one kernel call over the batch on the intra-op threads."""
    if fn(*pointers, batch, n, _padded(n), d, _threads(batch, batch * n * n)):
        raise MemoryError("small_head_attention: the C kernel could not allocate its scratch rows")


def _tracing() -> bool:
    return torch._C._is_torch_function_mode_enabled() or _get_current_dispatch_mode() is not None


class _NoGraph:
    """The context a kernel's forward gets where no gradient is recorded: what it saves for a backward is
    dropped."""

    def save_for_backward(self, *tensors: torch.Tensor) -> None:
        pass


def _apply(function: type[torch.autograd.Function], *args):
    """``function.apply(*args)`` while gradients are recorded; under ``no_grad`` or ``inference_mode`` the forward
    alone, the same kernel call without the autograd node: 20-30 us less per call, most of a batch-1 block's
    cost outside its kernel (an action takes seven such calls)."""
    if torch.is_grad_enabled():
        return function.apply(*args)
    return function.forward(_NoGraph(), *args)


class _SmallHeadAttention(torch.autograd.Function):
    @staticmethod
    def forward(ctx, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        lib = library()
        b, n, d = q.shape
        q = q.contiguous()  # (B, N, d)
        kt, vt = _transposed(k), _transposed(v)  # (B, d, NP) each
        out = torch.empty_like(q)  # (B, N, d)
        lse = q.new_empty(b, n)  # (B, N) log-sum-exp of each row's logits
        _run(lib.rm_attention_forward, tuple(t.data_ptr() for t in (q, kt, vt, out, lse)), b, n, d)
        ctx.save_for_backward(q, kt, vt, out, lse)
        return out

    @staticmethod
    def backward(ctx, dout: torch.Tensor):
        if torch.is_grad_enabled():  # create_graph=True: a second derivative would silently miss this block
            raise RuntimeError(
                "small_head_attention is differentiable once, and this backward was asked to build a graph "
                "(create_graph=True); build the network with RelationalBlock(fused=False) where its gradient is "
                "differentiated again, as for a gradient penalty"
            )
        q, kt, vt, out, lse = ctx.saved_tensors
        b, n, d = q.shape
        dout = dout.contiguous().float()  # (B, N, d)
        dq, dkt, dvt = torch.empty_like(q), torch.empty_like(kt), torch.empty_like(vt)  # dkt, dvt (B, d, NP)
        ptrs = tuple(t.data_ptr() for t in (dout, q, kt, vt, out, lse, dq, dkt, dvt))
        _run(library().rm_attention_backward, ptrs, b, n, d)
        return dq, dkt[:, :, :n].transpose(1, 2), dvt[:, :, :n].transpose(1, 2)  # (B, N, d) each


def small_head_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor | None:
    """``softmax_j(q_i . k_j) v_j`` for float32 CPU ``q, k, v (B, N, d)`` by the C kernel: ``(B, N, d)``; None
    where the kernel does not apply (another device or dtype), is not available, or while a torch function or
    dispatch mode traces the operators (FLOP counters see the standard attention operator instead)."""
    if q.device.type != "cpu" or q.dtype != torch.float32 or _tracing() or library() is None:
        return None
    return _apply(_SmallHeadAttention, q, k, v)


def _refuse_a_graph(name: str) -> None:
    """Raise in a pool's backward asked to build a graph: its gradient is not differentiable again."""
    if torch.is_grad_enabled():
        raise RuntimeError(
            f"{name} is differentiable once, and this backward was asked to build a graph (create_graph=True)"
        )


class _ChannelMaxPool(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: torch.Tensor, kernel: int, stride: int, pad: int) -> torch.Tensor:
        b, c, h, w = x.shape
        c_out = (c + 2 * pad - kernel) // stride + 1
        rows = b * h * w
        y = torch.empty((b, c_out, h, w), dtype=x.dtype, memory_format=torch.channels_last)  # (B, C', H, W)
        arg = torch.empty((b, h, w, c_out), dtype=torch.uint8)  # (B, H, W, C') the winning input channel
        bf16 = int(x.dtype == torch.bfloat16)
        library().rm_channel_pool_forward(
            x.data_ptr(),
            y.data_ptr(),
            arg.data_ptr(),
            rows,
            c,
            c_out,
            kernel,
            stride,
            pad,
            bf16,
            _threads(rows, rows * c),
        )
        ctx.save_for_backward(arg)
        ctx.in_shape = (b, c, h, w)
        return y

    @staticmethod
    def backward(ctx, dy: torch.Tensor):
        _refuse_a_graph("channel_max_pool")
        (arg,) = ctx.saved_tensors
        b, c, h, w = ctx.in_shape
        dy = dy.contiguous(memory_format=torch.channels_last)  # (B, C', H, W)
        dx = torch.empty((b, c, h, w), dtype=dy.dtype, memory_format=torch.channels_last)  # (B, C, H, W)
        rows = b * h * w
        bf16 = int(dy.dtype == torch.bfloat16)
        lib = library()
        if lib.rm_channel_pool_backward(
            dy.data_ptr(),
            dx.data_ptr(),
            arg.data_ptr(),
            rows,
            c,
            arg.shape[-1],
            bf16,
            _threads(rows, rows * c),
        ):
            raise ValueError(f"channel_max_pool: {c} channels; the kernel handles at most 256")
        return dx, None, None, None


def channel_max_pool(x: torch.Tensor, kernel: int, stride: int, pad: int) -> torch.Tensor | None:
    """Max-pooling over the channels of a channels_last ``x (B, C, H, W)`` (windows of ``kernel`` channels,
    ``stride``, ``pad`` on both sides): ``(B, C', H, W)`` channels_last, by the C kernel; None where it does not
    apply (another device, dtype or layout, more than 255 channels, tracing) or is not available."""
    if (
        x.device.type != "cpu"
        or x.dtype not in (torch.float32, torch.bfloat16)
        or x.dim() != 4
        or not x.is_contiguous(memory_format=torch.channels_last)
        or x.shape[1] > 255
        or _tracing()
        or library() is None
    ):
        return None
    return _apply(_ChannelMaxPool, x, int(kernel), int(stride), int(pad))


POOL_MAX_CHANNELS = 256
"""Channels the (channel, space) pool's row buffers hold."""


def _space_channel_pool_forward(
    x: torch.Tensor, kernel: tuple, stride: tuple, padding: tuple
) -> tuple[torch.Tensor, torch.Tensor]:
    """The C forward of the (channel, space) pool: ``(y (B, C', H', W') channels_last, arg (B, H', W', C') int32)``,
    arg the index ``(h W + w) C + c`` of each output's winner within its sample."""
    b, c, h, w = x.shape
    (kc, kh, kw), (sc, sh, sw), (pc, ph, pw) = kernel, stride, padding
    c_out = (c + 2 * pc - kc) // sc + 1
    h_out, w_out = (h + 2 * ph - kh) // sh + 1, (w + 2 * pw - kw) // sw + 1
    y = torch.empty((b, c_out, h_out, w_out), dtype=x.dtype, memory_format=torch.channels_last)
    arg = torch.empty((b, h_out, w_out, c_out), dtype=torch.int32)
    rows = b * h_out * w_out
    if library().rm_space_channel_pool_forward(
        x.data_ptr(),
        y.data_ptr(),
        arg.data_ptr(),
        b,
        h,
        w,
        c,
        h_out,
        w_out,
        c_out,
        kh,
        kw,
        sh,
        sw,
        ph,
        pw,
        kc,
        sc,
        pc,
        int(x.dtype == torch.bfloat16),
        _threads(rows, x.numel()),
    ):
        raise ValueError(
            f"space_channel_max_pool: {c} channels; the kernel handles at most {POOL_MAX_CHANNELS}"
        )
    return y, arg


class _SpaceChannelMaxPool(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: torch.Tensor, kernel: tuple, stride: tuple, padding: tuple) -> torch.Tensor:
        y, arg = _space_channel_pool_forward(x, kernel, stride, padding)
        ctx.save_for_backward(arg)
        ctx.in_shape = tuple(x.shape)
        return y  # (B, C', H', W') channels_last

    @staticmethod
    def backward(ctx, dy: torch.Tensor):
        _refuse_a_graph("space_channel_max_pool")
        (arg,) = ctx.saved_tensors
        b, c, h, w = ctx.in_shape
        dy = dy.contiguous(memory_format=torch.channels_last)  # (B, C', H', W'), in arg's order
        dx = torch.empty((b, c, h, w), dtype=dy.dtype, memory_format=torch.channels_last)  # (B, C, H, W)
        if library().rm_space_channel_pool_backward(
            dy.data_ptr(),
            dx.data_ptr(),
            arg.data_ptr(),
            b,
            c * h * w,
            math.prod(arg.shape[1:]),
            int(dy.dtype == torch.bfloat16),
            _threads(b, dx.numel()),
        ):
            raise MemoryError("space_channel_max_pool: the C kernel could not allocate its float32 row")
        return dx, None, None, None


def space_channel_max_pool(
    x: torch.Tensor, kernel: tuple[int, int, int], stride: tuple[int, int, int], padding: tuple[int, int, int]
) -> torch.Tensor | None:
    """MaxPool3D over (channels, height, width) of a float32 or bfloat16 channels_last ``x (B, C, H, W)`` (``kernel``,
    ``stride``, ``padding`` as ``(channels, height, width)``): ``(B, C', H', W')`` channels_last, by the C kernel,
    with the same values and winners as ``max_pool3d``; None where it does not apply (another device, dtype or
    layout, more than :data:`POOL_MAX_CHANNELS` channels, a sample of 2**31 elements, tracing) or is not
    available."""
    if (
        x.device.type != "cpu"
        or x.dtype not in (torch.float32, torch.bfloat16)
        or x.dim() != 4
        or not x.is_contiguous(memory_format=torch.channels_last)
        or x.shape[1] > POOL_MAX_CHANNELS
        or math.prod(x.shape[1:]) >= 2**31
        or _tracing()
        or library() is None
    ):
        return None
    return _apply(
        _SpaceChannelMaxPool, x, tuple(map(int, kernel)), tuple(map(int, stride)), tuple(map(int, padding))
    )


WGRAD_MAX_ROW = 32
"""Floats per kernel row (kernel width x input channels) the convolution + pool weight gradient handles."""
WGRAD_MAX_KERNEL_ROWS = 16
"""Kernel rows (kernel height) it handles (``WGRAD_MAX_KH`` in cpu_kernels.c)."""


STEM_CHANNELS = 16
"""Output channels of the convolutions whose float32 forward the convolution + pool kernel computes itself (the
agents' 7x7 stem): one pass per sample, the convolution's output kept in the cache for the pool."""
STEM_MAX_TAPS = 512
"""Kernel taps (KH x KW x input channels) it handles (``STEM_MAX_TAPS`` in cpu_kernels.c)."""


def _stem_forward(
    x, weight, bias, stride: int, padding: int, pool: tuple
) -> tuple[torch.Tensor, torch.Tensor, int]:
    """The C forward of the convolution + pool for 16 float32 output channels: ``(y (B, C', H', W') channels_last,
    arg (B, H', W', C') int32, Wz)``, ``arg`` as :func:`_space_channel_pool_forward` gives it."""
    b, ci, h, w = x.shape
    _, _, kh, kw = weight.shape
    hz, wz = (h + 2 * padding - kh) // stride + 1, (w + 2 * padding - kw) // stride + 1
    (kc, pkh, pkw), (sc, sh, sw), (pc, ph, pw) = pool
    c_out = (STEM_CHANNELS + 2 * pc - kc) // sc + 1
    h_out, w_out = (hz + 2 * ph - pkh) // sh + 1, (wz + 2 * pw - pkw) // sw + 1
    y = torch.empty((b, c_out, h_out, w_out), dtype=torch.float32, memory_format=torch.channels_last)
    arg = torch.empty((b, h_out, w_out, c_out), dtype=torch.int32)
    weight, bias = weight.contiguous(), bias.contiguous()  # (16, Ci, KH, KW), (16,)
    _raise_for(
        library().rm_conv_pool_forward(
            x.data_ptr(), weight.data_ptr(), bias.data_ptr(), y.data_ptr(), arg.data_ptr(),
            b, h, w, ci, kh, kw, stride, padding, hz, wz, h_out, w_out, c_out, pkh, pkw, sh, sw, ph, pw, kc, sc, pc,
            _threads(b, b * hz * wz * STEM_CHANNELS),
        ),
        "conv_space_channel_max_pool", f"at most {STEM_MAX_TAPS} taps",
    )  # fmt: skip
    return y, arg, wz


class _ConvSpaceChannelMaxPool(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, weight, bias, stride, padding, pool, dtype):
        # (B, Ci, H, W) uint8 pixels, channels_last -> the convolution in dtype -> the pool
        if dtype == torch.float32 and weight.shape[0] == STEM_CHANNELS and bias is not None:
            y, arg, z_width = _stem_forward(x, weight, bias, stride, padding, pool)  # one pass per sample
        else:  # PyTorch's convolution, then the pool
            b = bias.to(dtype) if bias is not None else None
            z = F.conv2d(x.to(dtype), weight.to(dtype), b, stride, padding)  # (B, Cz, Hz, Wz)
            z = z.contiguous(memory_format=torch.channels_last)
            y, arg = _space_channel_pool_forward(z, *pool)  # arg: each output's winner's position in z
            z_width = z.shape[3]
        ctx.save_for_backward(x, arg)
        ctx.conv = (tuple(weight.shape), stride, padding, z_width, bias is not None)
        return y  # (B, C', H', W') channels_last

    @staticmethod
    def backward(ctx, dy: torch.Tensor):
        _refuse_a_graph("conv_space_channel_max_pool")
        x, arg = ctx.saved_tensors
        (cz, ci, kh, kw), stride, padding, z_width, has_bias = ctx.conv
        b, _, h, w = x.shape
        dy = dy.contiguous(memory_format=torch.channels_last)  # (B, C', H', W'), in arg's order
        dw = torch.empty((cz, kh, kw, ci), dtype=torch.float32)  # (Cz, KH, KW, Ci)
        db = torch.empty(cz, dtype=torch.float32)
        if library().rm_conv_pool_weight_grad(
            dy.data_ptr(),
            arg.data_ptr(),
            x.data_ptr(),  # (B, H, W, Ci) in memory
            dw.data_ptr(),
            db.data_ptr(),
            b,
            math.prod(arg.shape[1:]),
            h,
            w,
            ci,
            z_width,
            cz,
            kh,
            kw,
            stride,
            padding,
            int(dy.dtype == torch.bfloat16),
            _threads(b, dy.numel() * kh * kw * ci),
        ):
            raise MemoryError(
                "conv_space_channel_max_pool: the C kernel could not allocate its scratch memory"
            )
        # dw as (Cz, Ci, KH, KW), channels_last in memory
        return None, dw.permute(0, 3, 1, 2), db if has_bias else None, None, None, None, None


def conv_space_channel_max_pool(
    x: torch.Tensor,
    conv: torch.nn.Conv2d,
    weight: torch.Tensor,
    pool: tuple[tuple[int, int, int], tuple[int, int, int], tuple[int, int, int]],
) -> torch.Tensor | None:
    """``space_channel_max_pool(conv2d(x, weight, conv.bias, ...), *pool)`` for uint8 pixels ``x (B, Ci, H, W)``
    on CPU, with ``conv``'s stride and padding and ``weight`` in place of its own (a pixel convolution passes
    ``conv.weight / 255``). Its backward gives the weight and bias gradients straight from the pool's output
    gradient and winners, in float32: the convolution's output gradient (zero but at one position in 8 for the
    agents' pool) is never formed, and pixels get no gradient. The convolution runs in the autocast dtype where
    autocast is on (PyTorch's), else in float32 (the kernel's own for :data:`STEM_CHANNELS` output channels with a
    bias, PyTorch's otherwise). None where it does not apply (another device or input dtype, a non-square
    stride or padding, dilation or groups, a kernel row over :data:`WGRAD_MAX_ROW` floats or more than
    :data:`WGRAD_MAX_KERNEL_ROWS` rows, tracing, the kernels unavailable): the caller composes the two layers."""
    cz, ci, kh, kw = weight.shape
    if (
        x.device.type != "cpu"
        or x.dtype != torch.uint8
        or x.dim() != 4
        or weight.dtype != torch.float32
        or conv.stride[0] != conv.stride[1]
        or not isinstance(conv.padding, tuple)
        or conv.padding[0] != conv.padding[1]
        or conv.dilation != (1, 1)
        or conv.groups != 1
        or conv.padding_mode != "zeros"
        or kw * ci > WGRAD_MAX_ROW
        or kh > WGRAD_MAX_KERNEL_ROWS
        or cz > POOL_MAX_CHANNELS
        or math.prod(x.shape[1:]) >= 2**31
        or _tracing()
        or library() is None
    ):
        return None
    dtype = torch.get_autocast_dtype("cpu") if torch.is_autocast_enabled("cpu") else torch.float32
    x = x.contiguous(memory_format=torch.channels_last)
    with torch.autocast("cpu", enabled=False):
        return _apply(
            _ConvSpaceChannelMaxPool,
            x,
            weight,
            conv.bias,
            int(conv.stride[0]),
            int(conv.padding[0]),
            tuple(tuple(map(int, t)) for t in pool),
            dtype,
        )


RESIDUAL_MAX_CHANNELS = 16
"""Channels (outer and inner) the residual block kernel handles (``RES_MAX_C`` in cpu_kernels.c)."""


def _raise_for(code: int, name: str, limits: str) -> None:
    """Raise for a block kernel's return code: 1 out of memory, 2 sizes over ``limits``."""
    if code == 1:
        raise MemoryError(f"{name}: the C kernel could not allocate its scratch memory")
    if code:
        raise ValueError(f"{name}: the kernel handles {limits}")


class _ResidualBlock(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, w1, b1, w2, b2, w3, b3):
        b, c, h, w = x.shape
        inner = w1.shape[0]
        weights = tuple(t.contiguous() for t in (w1, b1, w2, b2, w3, b3))
        y = torch.empty_like(x, memory_format=torch.channels_last)  # (B, C, H, W)
        a1 = x.new_empty(b, h, w, inner)  # (B, H, W, I) conv1(relu(x))
        a2 = x.new_empty(b, h, w, inner)  # (B, H, W, I) conv2(relu(a1))
        w1, b1, w2, b2, w3, b3 = weights
        _raise_for(
            library().rm_residual_forward(
                x.data_ptr(), y.data_ptr(), a1.data_ptr(), a2.data_ptr(),
                w1.data_ptr(), b1.data_ptr(), w2.data_ptr(), b2.data_ptr(), w3.data_ptr(), b3.data_ptr(),
                b, h, w, c, inner, _threads(b, x.numel() * inner),
            ),
            "residual_block", f"at most {RESIDUAL_MAX_CHANNELS} channels",
        )  # fmt: skip
        ctx.save_for_backward(x, a1, a2, w1, w2, w3)
        return y

    @staticmethod
    def backward(ctx, gy: torch.Tensor):
        _refuse_a_graph("residual_block")
        x, a1, a2, w1, w2, w3 = ctx.saved_tensors
        b, c, h, w = x.shape
        inner = w1.shape[0]
        gy = gy.contiguous(memory_format=torch.channels_last)  # (B, C, H, W)
        gx = torch.empty_like(x, memory_format=torch.channels_last)
        gw1, gw2, gw3 = torch.empty_like(w1), torch.empty_like(w2), torch.empty_like(w3)
        gb1, gb2, gb3 = x.new_empty(inner), x.new_empty(inner), x.new_empty(c)
        _raise_for(
            library().rm_residual_backward(
                gy.data_ptr(), x.data_ptr(), a1.data_ptr(), a2.data_ptr(), gx.data_ptr(),
                w1.data_ptr(), w2.data_ptr(), w3.data_ptr(),
                gw1.data_ptr(), gb1.data_ptr(), gw2.data_ptr(), gb2.data_ptr(), gw3.data_ptr(), gb3.data_ptr(),
                b, h, w, c, inner, _threads(b, x.numel() * inner * 9),
            ),
            "residual_block", f"at most {RESIDUAL_MAX_CHANNELS} channels",
        )  # fmt: skip
        return gx, gw1, gb1, gw2, gb2, gw3, gb3


def _input_applies(x: torch.Tensor, max_channels: int) -> bool:
    """Whether a block kernel takes ``x``: a float32 channels_last CPU tensor of at most ``max_channels`` channels,
    autocast off, no tracing; the kernels loaded."""
    return (
        x.device.type == "cpu"
        and x.dtype == torch.float32
        and x.dim() == 4
        and not torch.is_autocast_enabled("cpu")
        and x.is_contiguous(memory_format=torch.channels_last)
        and x.shape[1] <= max_channels
        and not _tracing()
        and library() is not None
    )


def _plain(conv: torch.nn.Conv2d) -> bool:
    """A convolution a block kernel computes: with a bias, stride and dilation 1, one group, zero padding."""
    return (
        conv.bias is not None
        and conv.stride == (1, 1)
        and conv.dilation == (1, 1)
        and conv.groups == 1
        and conv.padding_mode == "zeros"
    )


_fits: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _convs_fit(fit, convs: tuple[torch.nn.Conv2d, ...]) -> bool:
    """``fit(*convs)``, the kernel's checks of its convolutions' shapes, memoised for these very modules (held
    weakly): they are fixed when a network is built, and checking them anew took 10-20 us of a 30 us batch-1
    block."""
    entry = _fits.get(convs[0])
    if entry is not None and entry[0] is fit and all(r() is c for r, c in zip(entry[1], convs[1:])):
        return entry[2]
    verdict = bool(fit(*convs))
    _fits[convs[0]] = (fit, tuple(weakref.ref(c) for c in convs[1:]), verdict)
    return verdict


def _float32(*tensors: torch.Tensor) -> bool:
    return all(t.dtype == torch.float32 for t in tensors)


def _residual_convs_fit(conv1: torch.nn.Conv2d, conv2: torch.nn.Conv2d, conv3: torch.nn.Conv2d) -> bool:
    """The residual kernel's bottleneck: plain 1x1 (C -> I), 3x3 of padding 1 (I -> I), 1x1 (I -> C), I and C at
    most :data:`RESIDUAL_MAX_CHANNELS`."""
    inner = conv1.out_channels
    return (
        all(_plain(conv) for conv in (conv1, conv2, conv3))
        and inner <= RESIDUAL_MAX_CHANNELS
        and (conv1.kernel_size, conv2.kernel_size, conv3.kernel_size) == ((1, 1), (3, 3), (1, 1))
        and (conv1.padding, conv2.padding, conv3.padding) == ((0, 0), (1, 1), (0, 0))
        and conv3.out_channels == conv1.in_channels
        and conv2.in_channels == conv2.out_channels == conv3.in_channels == inner
    )


def residual_block(
    x: torch.Tensor, conv1: torch.nn.Conv2d, conv2: torch.nn.Conv2d, conv3: torch.nn.Conv2d
) -> torch.Tensor | None:
    """``x + conv3(relu(conv2(relu(conv1(relu(x))))))`` for a float32 channels_last ``x (B, C, H, W)`` on CPU, with
    1x1 ``conv1`` and ``conv3`` and a 3x3 ``conv2`` of padding 1 (the paper's bottleneck block), by the C kernel:
    ``(B, C, H, W)`` channels_last, differentiable once (input, weights and biases). The seven operators run one
    sample at a time while it is in the cache, instead of seven passes over the batch. None where it does not apply
    (another device or dtype, autocast on, another layout or kernel shape, more than :data:`RESIDUAL_MAX_CHANNELS`
    channels, a convolution without bias or of other stride, padding, dilation or groups, tracing) or is not
    available: the caller composes the layers."""
    if (
        not _input_applies(x, RESIDUAL_MAX_CHANNELS)
        or conv1.in_channels != x.shape[1]
        or not _convs_fit(_residual_convs_fit, (conv1, conv2, conv3))
    ):
        return None
    params = (conv1.weight, conv1.bias, conv2.weight, conv2.bias, conv3.weight, conv3.bias)
    return _apply(_ResidualBlock, x, *params) if _float32(*params) else None


RELATIONAL_MAX_CHANNELS = 16
"""Channels the whole relational block kernel handles (``REL_MAX_C`` in cpu_kernels.c)."""


class _RelationalBlock(torch.autograd.Function):
    @staticmethod
    def forward(ctx, u, wq, bq, wk, bk, wv, bv, we, be):
        b, c, h, w = u.shape
        d, n = wq.shape[0], h * w
        weights = tuple(t.contiguous() for t in (wq, bq, wk, bk, wv, bv, we, be))
        y = torch.empty_like(u, memory_format=torch.channels_last)  # (B, C, H, W)
        att = u.new_empty(b, n, d)  # (B, N, D) the attention's output
        lse = u.new_empty(b, n)  # (B, N) log-sum-exp of each row's logits
        code = library().rm_relational_forward(
            u.data_ptr(), y.data_ptr(), att.data_ptr(), lse.data_ptr(), *(t.data_ptr() for t in weights),
            b, n, _padded(n), c, d, _threads(b, b * n * n),
        )  # fmt: skip
        _raise_for(code, "relational_block", f"at most {RELATIONAL_MAX_CHANNELS} channels, and D <= C")
        ctx.save_for_backward(u, att, lse, *weights[:7])
        return y

    @staticmethod
    def backward(ctx, dy: torch.Tensor):
        _refuse_a_graph("relational_block")
        u, att, lse, wq, bq, wk, bk, wv, bv, we = ctx.saved_tensors
        b, c, h, w = u.shape
        d, n = wq.shape[0], h * w
        dy = dy.contiguous(memory_format=torch.channels_last)  # (B, C, H, W)
        du = torch.empty_like(u, memory_format=torch.channels_last)
        grads = [torch.empty_like(t) for t in (wq, bq, wk, bk, wv, bv, we)] + [u.new_empty(c)]
        code = library().rm_relational_backward(
            dy.data_ptr(), u.data_ptr(), att.data_ptr(), lse.data_ptr(), du.data_ptr(),
            *(t.data_ptr() for t in (wq, bq, wk, bk, wv, bv, we)), *(g.data_ptr() for g in grads),
            b, n, _padded(n), c, d, _threads(b, b * n * n),
        )  # fmt: skip
        _raise_for(code, "relational_block", f"at most {RELATIONAL_MAX_CHANNELS} channels, and D <= C")
        return du, *grads


def _relational_convs_fit(
    q: torch.nn.Conv2d, k: torch.nn.Conv2d, v: torch.nn.Conv2d, e: torch.nn.Conv2d
) -> bool:
    """The relational kernel's projections: plain 1x1 convolutions q, k, v (C -> D) and e (D -> C), D <= C."""
    c, d = q.in_channels, q.out_channels
    return (
        all(_plain(m) and m.kernel_size == (1, 1) and m.padding == (0, 0) for m in (q, k, v, e))
        and all(m.in_channels == c and m.out_channels == d for m in (k, v))
        and d <= c
        and e.in_channels == d
        and e.out_channels == c
    )


def relational_block(
    u: torch.Tensor, q: torch.nn.Conv2d, k: torch.nn.Conv2d, v: torch.nn.Conv2d, e: torch.nn.Conv2d
) -> torch.Tensor | None:
    """``u + e(softmax_j(q(u)_i . k(u)_j) v(u)_j)`` for a float32 channels_last ``u (B, C, H, W)`` on CPU, with 1x1
    convolutions ``q``, ``k``, ``v`` (C -> D) and ``e`` (D -> C), by the C kernel: the projections and the skip
    inside the attention kernel's pass over each sample. ``(B, C, H, W)`` channels_last, differentiable once. None
    where it does not apply (another device or dtype, autocast on, another layout, more than
    :data:`RELATIONAL_MAX_CHANNELS` channels, convolutions other than 1x1 with bias, tracing) or is not available:
    the caller composes the layers."""
    if (
        not _input_applies(u, RELATIONAL_MAX_CHANNELS)
        or q.in_channels != u.shape[1]
        or not _convs_fit(_relational_convs_fit, (q, k, v, e))
    ):
        return None
    params = (q.weight, q.bias, k.weight, k.bias, v.weight, v.bias, e.weight, e.bias)
    return _apply(_RelationalBlock, u, *params) if _float32(*params) else None


CONV4_MAX_OUT_CHANNELS = 64
"""Output channels the 4x4 stride-2 input-gradient kernel handles (``CONV4_MAX_O`` in cpu_kernels.c)."""


def conv_input_grad(
    gz: torch.Tensor,
    weight: torch.Tensor,
    input_shape: tuple[int, ...],
    stride: list[int],
    padding: list[int],
    dilation: list[int],
    groups: int,
) -> torch.Tensor | None:
    """The input gradient ``(B, 4, H, W)`` (channels_last) of a convolution of 4 input channels with a 4x4 kernel,
    stride 2 and padding 1 (the reward network's first layer on 4-frame stacks), from its float32 channels_last
    output gradient ``gz (B, O, H / 2, W / 2)`` and its ``weight (O, 4, 4, 4)``, by the C kernel; ``H``, ``W``
    even. Not itself differentiable: a custom autograd Function's forward calls it. None where it does not apply
    (another convolution, dtype, device or layout, more than :data:`CONV4_MAX_OUT_CHANNELS` output channels,
    tracing) or is not available: the caller takes PyTorch's kernel."""
    lib = library()
    if gz.dim() != 4 or len(input_shape) != 4:
        return None
    b, o = gz.shape[0], gz.shape[1]
    if not (
        lib is not None
        and hasattr(lib, "rm_conv4s2_input_grad")
        and (list(stride), list(padding), list(dilation), groups) == ([2, 2], [1, 1], [1, 1], 1)
        and gz.device.type == "cpu"
        and gz.dtype == weight.dtype == torch.float32
        and gz.is_contiguous(memory_format=torch.channels_last)
        and tuple(weight.shape) == (o, 4, 4, 4)
        and o <= CONV4_MAX_OUT_CHANNELS
        and input_shape[0] == b
        and input_shape[1] == 4
        and input_shape[2] % 2 == 0
        and input_shape[3] % 2 == 0
        and tuple(gz.shape[2:]) == (input_shape[2] // 2, input_shape[3] // 2)
        and not _tracing()
    ):
        return None
    h, w = input_shape[2], input_shape[3]
    weight = weight.contiguous()
    gx = torch.empty((b, 4, h, w), dtype=gz.dtype, memory_format=torch.channels_last)
    code = lib.rm_conv4s2_input_grad(
        gz.data_ptr(), weight.data_ptr(), gx.data_ptr(), b, h, w, o, _threads(b, gx.numel() * o)
    )
    _raise_for(code, "conv_input_grad", f"at most {CONV4_MAX_OUT_CHANNELS} output channels")
    return gx
