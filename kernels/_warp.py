"""Warp initialisation, torch interop, launch and input checks shared by every op.

This is the only module that calls ``wp.init()`` or touches ``wp.config``. Every op module imports
``wp`` from here.

How an op is built (see ``kernels/geometry.py`` ``backproject`` for the pattern):

* Warp kernels at module scope, generic over ``wp.Float`` so float32 and float64 run the same source,
  ``enable_backward=False`` (backwards are written by hand, as gather-form kernels where possible).
* A :func:`warp_op` (a ``torch.library.custom_op`` with a direct eager path, :class:`WarpOp`) for the
  forward and one for the backward, each with ``register_fake``, tied together with
  ``register_autograd``. This makes the op differentiable, usable inside ``torch.compile``,
  capturable in CUDA graphs, and cheap to call eagerly.
* A public typed function that checks its inputs with the helpers below (clear ``TypeError`` /
  ``ValueError`` naming the argument), makes them contiguous, and calls the forward op.
"""
from __future__ import annotations

import ctypes
import threading
import weakref

import torch
import warp as wp

wp.config.log_level = wp.LOG_WARNING  # no init banner or per-module load lines
wp.init()

FLOAT_DTYPES = (torch.float32, torch.float64)


def wp_device(t: torch.Tensor) -> str:
    """Warp device string for a torch tensor's device."""
    if t.device.type == "cpu":
        return "cpu"
    index = t.device.index if t.device.index is not None else torch.cuda.current_device()
    return f"cuda:{index}"


def to_wp(t: torch.Tensor):
    """Zero-copy Warp array descriptor (``array_t``) of a tensor, the cheapest conversion Warp has
    (what ``wp.from_torch(t, return_ctype=True)`` builds, without its generality).

    The descriptor holds only the pointer: the caller keeps ``t`` alive until the launch is queued.
    """
    size = t.element_size()
    return _array_t(t.data_ptr(), 0, t.dim(), t.shape, tuple(s * size for s in t.stride()))


try:
    from warp.types import array_t as _array_t
except ImportError:  # warp >= 1.10 keeps it in the private module
    from warp._src.types import array_t as _array_t


_STREAMS: dict[tuple[int, int], "wp.Stream"] = {}


def _warp_stream(device: torch.device) -> "wp.Stream":
    """The Warp view of torch's current stream on ``device``, cached per stream handle: making a
    fresh ``wp.Stream`` per launch would create (and destroy) a CUDA event every time."""
    ts = torch.cuda.current_stream(device)
    key = (ts.device.index, ts.cuda_stream)
    stream = _STREAMS.get(key)
    if stream is None:
        stream = _STREAMS[key] = wp.stream_from_torch(ts)
    return stream


# (generic kernel, torch dtype) -> its concrete overload (filled by declare_float_overloads)
_OVERLOADS: dict[tuple[object, torch.dtype], object] = {}
# kernel -> (rank, torch dtype) of each of its array arguments ((None, None) for the others; dtype
# None for a generic wp.Float array, which takes the launch's dtype)
_ARRAY_SPECS: dict[object, list] = {}
_FIXED_DTYPES = {wp.int32: torch.int32, wp.float32: torch.float32, wp.float64: torch.float64}


def _array_specs(kernel) -> list:
    specs = []
    for arg in kernel.adj.args:
        ndim = getattr(arg.type, "ndim", None)
        fixed = None if ndim is None else _FIXED_DTYPES.get(arg.type.dtype)
        specs.append((ndim, fixed))
    return specs


def launch(kernel, dim, inputs, device: torch.device, dtype: torch.dtype | None = None, block_dim: int | None = None) -> None:
    """Launch ``kernel`` over ``dim`` on ``device``, on torch's current stream.

    ``inputs`` may hold torch tensors (passed zero-copy as array descriptors), descriptors made by
    :func:`to_wp`, or plain scalars / Warp values. A generic (``wp.Float``) kernel runs its
    overload for ``dtype`` (default: the first tensor's). ``block_dim`` set: a tiled launch
    (``wp.launch_tiled``) with that many threads per block (on the CPU without
    ``wp.config.enable_cpu_blocks``, where a block is one thread, with one).

    This is the hot path of every op (one call per kernel launch), so it does the least Python
    work that keeps it safe: one pass over the arguments, device and dtype compared per tensor.

    Raises:
        ValueError: a tensor argument is not on ``device``, not in ``dtype`` or not of its array's
            rank (a kernel handed a pointer to another device's memory would crash, one of another
            dtype or rank read garbage or past the end), a tensor where the kernel takes a scalar, or
            a wrong number of arguments.
        TypeError: an array argument that is neither a tensor nor a :func:`to_wp` descriptor.
    """
    if not isinstance(device, torch.device):
        device = torch.device(device)
    specs = _ARRAY_SPECS.get(kernel)
    if specs is None:
        specs = _ARRAY_SPECS[kernel] = _array_specs(kernel)
    if len(inputs) != len(specs):
        # A replayed launch would keep the missing arguments of the previous call.
        raise ValueError(f"Warp kernel {kernel.key} takes {len(specs)} arguments, got {len(inputs)}")
    for k, a in enumerate(inputs):
        ndim, want = specs[k]
        if isinstance(a, torch.Tensor):
            if ndim is None:
                _bad_argument(kernel, k, a, device, want, ndim)
            if want is None:
                if dtype is None:
                    dtype = a.dtype
                want = dtype
            # The descriptors carry no dtype and Warp does not check them: a tensor of another dtype
            # or rank would be read as this kernel's floats (garbage, or past its end).
            if a.device != device or a.dtype != want or a.dim() != ndim:
                _bad_argument(kernel, k, a, device, want, ndim)
        elif ndim is not None and not isinstance(a, ctypes.Structure):
            raise TypeError(
                f"Warp kernel {kernel.key} takes a {ndim}-D array (a tensor or a to_wp descriptor) for "
                f"{kernel.adj.args[k].label}, got {type(a).__name__}"
            )
    if 0 in dim:  # nothing to run (wp.launch returns no record for an empty launch)
        return
    k_ = _OVERLOADS.get((kernel, dtype), kernel)
    if device.type == "cuda":
        stream = _warp_stream(device)
        dev = stream.device
    else:
        stream, dev = None, "cpu"
        if block_dim is not None and not wp.config.enable_cpu_blocks:
            # Without cooperative CPU blocks every lane of a tiled launch runs as a block of its own
            # (wp.block_dim() == 1): launch one lane per block, or each lane repeats the block's work.
            block_dim = 1
    _replay(k_, tuple(dim), inputs, dev, stream, block_dim)


_WP_SCALARS = (wp.float32, wp.float64)
# per thread: (kernel, device, block_dim, cpu blocks) -> [wp.Launch, its dim, per argument the
# (shape, strides) of the tensor whose descriptor the launch holds, or None]
_LAUNCHES = threading.local()


def _replay(kernel, dim: tuple, inputs, dev, stream, block_dim: int | None) -> None:
    """``wp.launch`` through a recorded launch per kernel and device (``wp.Launch``, Warp's replay
    object): the first call records it, later calls set the parameters in place and launch. A tensor
    laid out as the one before at its position only swaps the data pointer of the descriptor the
    launch holds. This skips most of ``wp.launch``'s per-call Python and the descriptors' building
    (a 4-array launch: 20 -> 9 us of host time on a CPU here).

    The key holds ``wp.config.enable_cpu_blocks`` because a recorded CPU launch keeps the block size
    it resolved (1 without cooperative blocks)."""
    cache = getattr(_LAUNCHES, "cmds", None)
    if cache is None:
        cache = _LAUNCHES.cmds = {}
    key = (kernel, str(dev), block_dim, dev == "cpu" and bool(wp.config.enable_cpu_blocks))
    full_dim = dim if block_dim is None else (*dim, block_dim)
    entry = cache.get(key)
    if entry is None:
        descs = [to_wp(a) if isinstance(a, torch.Tensor) else a for a in inputs]
        cmd = wp.launch(kernel, dim=full_dim, inputs=descs, device=dev, stream=stream, block_dim=block_dim or 256,
                        record_cmd=True)  # fmt: skip
        entry = cache[key] = [cmd, full_dim, [None] * len(inputs)]
        for i, a in enumerate(inputs):  # hold our descriptors, whose fields the next calls update
            if isinstance(a, torch.Tensor):
                cmd.set_param_at_index_from_ctype(i, descs[i])
                entry[2][i] = (a.shape, a.stride())
        cmd.launch(stream)
        return
    cmd, _, layouts = entry
    if entry[1] != full_dim:
        cmd.set_dim(full_dim)
        entry[1] = full_dim
    params = cmd.params
    for i, a in enumerate(inputs):
        if isinstance(a, torch.Tensor):
            layout = (a.shape, a.stride())
            if layouts[i] == layout:
                params[i + 1].data = a.data_ptr()
            else:
                cmd.set_param_at_index_from_ctype(i, to_wp(a))
                layouts[i] = layout
        elif isinstance(a, ctypes.Structure):  # a descriptor from to_wp
            cmd.set_param_at_index_from_ctype(i, a)
            layouts[i] = None
        elif isinstance(a, (bool, int, float)):  # launch() let only scalar parameters get here
            cmd.set_param_at_index_from_ctype(i, a)
        elif type(a) in _WP_SCALARS:  # scalar(): wp.float32(v) / wp.float64(v)
            cmd.set_param_at_index_from_ctype(i, a.value)
        else:  # another Warp value: Warp packs (and checks) it, into a parameter that is not ours
            cmd.set_param_at_index(i, a)
            layouts[i] = None
    cmd.launch(stream)


def _bad_argument(kernel, k: int, a: torch.Tensor, device: torch.device, dtype: torch.dtype, ndim) -> None:
    labels = [arg.label for arg in kernel.adj.args]
    name = labels[k] if k < len(labels) else f"#{k}"
    if a.device != device:
        raise ValueError(
            f"Warp kernel {kernel.key} launches on {device} but its argument {name} has {_describe(a)}; "
            f"put every tensor on one device"
        )
    if ndim is None:
        raise ValueError(f"Warp kernel {kernel.key} takes a scalar for {name}, got a tensor of {_describe(a)}")
    if a.dim() != ndim:
        raise ValueError(f"Warp kernel {kernel.key} takes a {ndim}-D array for {name}, got {_describe(a)}")
    raise ValueError(
        f"Warp kernel {kernel.key} takes {dtype} for {name}, got {_describe(a)}; "
        f"use one floating dtype for every float tensor"
    )


def scalar(value: float, dtype: torch.dtype):
    """A Python float as the Warp scalar matching ``dtype`` (for generic kernels)."""
    return wp.float64(value) if dtype == torch.float64 else wp.float32(value)


# ----------------------------------------------------------------------------------------------
# input checks


def _describe(t: torch.Tensor) -> str:
    return f"shape {tuple(t.shape)}, dtype {t.dtype}, device {t.device}"


def check_tensor(
    name: str,
    t,
    ndim: int | None = 4,
    channels: int | tuple[int, ...] | None = None,
    float_only: bool = True,
    layout: str = "(B, C, H, W)",
) -> torch.Tensor:
    """Check one tensor argument and return it contiguous.

    Raises:
        TypeError: not a tensor, or not float32/float64 when ``float_only``.
        ValueError: wrong rank, wrong channel count, or empty.
    """
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor {layout}, got {type(t).__name__}")
    if float_only and t.dtype not in FLOAT_DTYPES:
        raise TypeError(f"{name} must be float32 or float64, got {_describe(t)}")
    if ndim is not None and t.dim() != ndim:
        raise ValueError(f"{name} must be {ndim}-D {layout}, got {_describe(t)}")
    if channels is not None:
        allowed = (channels,) if isinstance(channels, int) else tuple(channels)
        if t.shape[1] not in allowed:
            want = " or ".join(str(c) for c in allowed)
            raise ValueError(f"{name} must have {want} channel(s) in dim 1 {layout}, got {_describe(t)}")
    if t.numel() == 0:
        raise ValueError(f"{name} must not be empty, got {_describe(t)}")
    if t.device.type not in ("cpu", "cuda"):
        raise ValueError(f"{name} must be on a CPU or CUDA device, got {_describe(t)}")
    return t.contiguous()


def check_like(name: str, t: torch.Tensor, ref_name: str, ref: torch.Tensor, dims=(0, 2, 3)) -> None:
    """Check that ``t`` matches ``ref`` in dtype, device and the listed dimensions."""
    if t.device != ref.device:
        raise ValueError(f"{name} is on {t.device} but {ref_name} is on {ref.device}; put them on one device")
    if t.dtype != ref.dtype:
        raise TypeError(f"{name} has dtype {t.dtype} but {ref_name} has {ref.dtype}; use one dtype")
    for d in dims:
        if t.shape[d] != ref.shape[d]:
            what = {0: "batch size", 2: "height", 3: "width"}.get(d, f"size of dim {d}")
            raise ValueError(
                f"{name} {what} (dim {d}) is {t.shape[d]} but {ref_name}'s is {ref.shape[d]}: "
                f"{name} has {_describe(t)}, {ref_name} has {_describe(ref)}"
            )


def host_checks_allowed(t: torch.Tensor) -> bool:
    """Whether a check that reads values on the host (a sync) may run: not while torch.compile
    traces, nor while a CUDA graph is being captured."""
    return not (torch.compiler.is_compiling() or (t.is_cuda and torch.cuda.is_current_stream_capturing()))


# Value checks that passed, per tensor: (id, what) -> (weak reference, in-place version counter).
_CHECKED: dict[tuple[int, str], tuple] = {}


def checked_before(t: torch.Tensor, what: str) -> bool:
    """Whether the value check ``what`` passed on this very tensor (the same live object, by weak
    reference) and torch has not written to it since (its version counter). Writes the counter does
    not see: through ``.data``, a NumPy or DLPack view of the memory, a CUDA-graph replay or a kernel
    writing into the tensor. Inference-mode tensors have no counter: they are always checked. Ops
    run per scale and per source in a training step on the same intrinsics and poses, and every
    value check is a host synchronisation."""
    if t.is_inference():
        return False
    entry = _CHECKED.get((id(t), what))
    return entry is not None and entry[0]() is t and entry[1] == t._version


def remember_checked(t: torch.Tensor, what: str) -> None:
    if t.is_inference():
        return
    if len(_CHECKED) > 256:  # dead entries of freed tensors: drop them all now and then
        _CHECKED.clear()
    _CHECKED[(id(t), what)] = (weakref.ref(t), t._version)


def check_matrices(name: str, t, n: int, batch: int, ref: torch.Tensor, finite: bool = True) -> torch.Tensor:
    """Check a (B, n, n) matrix argument (intrinsics, poses): shape, dtype, device and, unless
    ``finite=False`` (the caller folds it into one host check of its own), finiteness (once per
    unchanged tensor, see :func:`checked_before`)."""
    given = t
    t = check_tensor(name, t, ndim=3, layout=f"(B, {n}, {n})")
    if tuple(t.shape[1:]) != (n, n):
        raise ValueError(f"{name} must be (B, {n}, {n}), got {_describe(t)}")
    check_like(name, t, "the image argument", ref, dims=())
    if t.shape[0] != batch:
        raise ValueError(f"{name} batch size is {t.shape[0]} but the image argument's is {batch}")
    # A host check costs a sync, and is illegal while a CUDA graph is being captured or a graph is
    # being traced by torch.compile: skip it there.
    if finite and host_checks_allowed(t) and not checked_before(given, "finite"):
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"{name} must be finite, got NaN or Inf in {_describe(t)}")
        remember_checked(given, "finite")
    return t


def check_min_size(name: str, t: torch.Tensor, min_h: int, min_w: int, why: str) -> None:
    if t.shape[-2] < min_h or t.shape[-1] < min_w:
        raise ValueError(f"{name} must be at least {min_h}x{min_w} pixels ({why}), got {_describe(t)}")


def declare_float_overloads(*kernels) -> None:
    """Declare the float32 and float64 instances of generic (``wp.Float``) kernels up front, so
    their module compiles once with both instead of being rebuilt on the first launch of each."""
    for kernel in kernels:
        for T in (wp.float32, wp.float64):
            types = {}
            for a in kernel.adj.args:
                t = a.type
                if wp.types.is_array(t) and t.dtype is wp.Float:
                    types[a.label] = wp.array(dtype=T, ndim=t.ndim)
                elif t is wp.Float:
                    types[a.label] = T
            if types:
                _OVERLOADS[(kernel, torch.float32 if T is wp.float32 else torch.float64)] = wp.overload(kernel, types)


# ----------------------------------------------------------------------------------------------
# ops: a torch.library custom op for the compiler, a direct path for eager calls


_PLAIN = (torch.Tensor, torch.nn.Parameter)
_is_functorch_wrapped = torch._C._functorch.is_functorch_wrapped_tensor  # vmap / grad / jvp levels


class WarpOp:
    """A ``torch.library.custom_op`` (``movingindoor::<name>``) with a direct eager path.

    Under ``torch.compile`` / ``torch.export``, ``torch.jit.trace`` or a torch dispatch mode
    (``make_fx``, ``FlopCounterMode``), or given a tensor subclass (the fake and functional tensors
    of tracing) or a tensor of a ``torch.func`` transform (vmap, grad), a call goes through the
    custom op, so the compiler sees an opaque op with a
    fake implementation and a registered backward. Any other call skips the dispatcher: it runs
    ``fn`` directly, inside a ``torch.autograd.Function`` once a backward is registered. The
    dispatcher round trip is the largest host cost of a call (measured on an H100 host: a few
    hundred microseconds per op call, against tens for the launches), and eager training calls
    the ops hundreds of times per step. Both paths run the same ``fn``, setup and backward.
    """

    def __init__(self, name: str, fn):
        self.name = name
        self.fn = fn
        self.op = torch.library.custom_op(f"movingindoor::{name}", fn, mutates_args=())
        self._apply = None

    def register_fake(self, fake):
        """Decorator: the fake (meta) implementation, as ``CustomOpDef.register_fake``."""
        return self.op.register_fake(fake)

    def register_autograd(self, backward, setup_context) -> None:
        """``backward(ctx, *grads)`` and ``setup_context(ctx, inputs, output)`` as for
        ``torch.library.register_autograd``; they serve both paths."""
        self.op.register_autograd(backward, setup_context=setup_context)
        fn = self.fn

        def forward(ctx, *args):
            output = fn(*args)
            setup_context(ctx, args, output)
            return output

        # (forward with ctx, not a separate setup_context: that form goes through functorch's
        # slower custom_function_call)
        function = type(
            f"{self.name}_function",
            (torch.autograd.Function,),
            {
                "forward": staticmethod(forward),
                # like the custom op's backward, not differentiable again (an error, not zeros)
                "backward": staticmethod(torch.autograd.function.once_differentiable(backward)),
            },
        )
        self._apply = function.apply

    def __call__(self, *args):
        if (
            torch.compiler.is_compiling()
            or torch._C._len_torch_dispatch_stack() > 0  # make_fx, FlopCounterMode, other dispatch modes
            or torch.jit.is_tracing()
            or any(isinstance(a, torch.Tensor) and (type(a) not in _PLAIN or _is_functorch_wrapped(a)) for a in args)
        ):
            return self.op(*args)
        if self._apply is not None and torch.is_grad_enabled() and any(
            isinstance(a, torch.Tensor) and a.requires_grad for a in args
        ):
            return self._apply(*args)
        return self.fn(*args)


def warp_op(name: str):
    """Decorator: ``@warp_op("name")`` makes a :class:`WarpOp` of the decorated function."""
    return lambda fn: WarpOp(name, fn)
