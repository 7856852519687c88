"""Per-lane functions compiled into one fused CPU kernel (an XLA FFI call).

Why (docs/performance.md): XLA-CPU compiles a batched vector field into ~20
loop kernels and, having no multi-output fusion, recomputes in each of them
every intermediate it needs (sin(theta) 7 times, the contact forces 5-7
times). `lane_kernel(fn, *example)` instead traces `fn` for one lane (a pure
jax.numpy function of scalars and small arrays, such as
`dynamics.vector_field`), writes its jaxpr out as straight-line C++ inside
one loop over the lanes, compiles that with the system's C++ compiler and
registers it with XLA as an FFI target. Every intermediate is then computed
once per lane, and the compiler vectorises the loop over the lanes.

The jax.numpy function stays the definition: the C++ is generated from its
jaxpr whenever it is traced, operation for operation in the same order, in
IEEE double arithmetic (no fast-math, no contraction into fused
multiply-adds). It agrees with XLA's evaluation bit for bit except where
XLA-CPU contracts a product and a sum into a fused multiply-add, and in exp
(both within 1 ulp of the C library's); tests/accel/test_kernels.py checks both.
The kernel has no derivative and no batching rule: it serves the ensemble
engine's forward solves, and jax.numpy serves everything else.

The shared library is cached on disk, keyed by the source, the compiler and
the CPU (`JAXRAIL_KERNEL_DIR`, default ~/.cache/jaxrail/kernels).
"""

from __future__ import annotations

import ctypes
import hashlib
import math
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend import core as jex_core

# IEEE arithmetic (-ffp-contract=off, no fast-math); errno and FP traps off
# so that sqrt and floor inline and selects vectorise; the widest vectors
# the CPU has (AVX-512 where -march=native finds it: the engine 1.3x
# faster than with 256-bit vectors, results bit for bit the same, since
# every lane does the same IEEE operations; AVX2 elsewhere);
# instructions scheduled before register allocation, register pressure
# aware (the vector field: 0.123 -> 0.102 us per lane, docs/performance.md)
CXX_FLAGS = (
    "-O3", "-march=native", "-mprefer-vector-width=512", "-fPIC", "-shared", "-std=c++17",
    "-fopenmp-simd", "-ffp-contract=off", "-fno-math-errno", "-fno-trapping-math",
    "-fschedule-insns", "-fsched-pressure",
)  # fmt: skip


class KernelUnavailable(RuntimeError):
    """No C++ compiler, or the function uses an operation the generator does not write."""


_PRELUDE = r"""
#include <cmath>
#include <cstdint>
#include <cstring>
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

// max/min as XLA computes them: a NaN operand gives NaN
// (isunordered rather than a != a: gcc's vectoriser fails on the selects of
// booleans it makes of chained a != a tests)
static inline double jr_max(double a, double b) { return __builtin_isunordered(a, b) ? a + b : (a > b ? a : b); }
static inline double jr_min(double a, double b) { return __builtin_isunordered(a, b) ? a + b : (a < b ? a : b); }

// 2^k for an integer k in [-1022, 1023]: the exponent bits of k + 1023, put
// there from the low mantissa bits of (k + 1023) + 2^52 (no double-to-integer
// conversion, which AVX2 cannot vectorise)
static inline double jr_pow2(double k) {
  double m = (k + 1023.0) + 0x1p52;
  uint64_t bits;
  std::memcpy(&bits, &m, 8);
  bits <<= 52;
  double out;
  std::memcpy(&out, &bits, 8);
  return out;
}

// exp(x) within 1 ulp (fdlibm's e_exp.c, branch-free so that the lane loop vectorises)
static inline double jr_exp(double x) {
  const double ln2hi = 6.93147180369123816490e-01, ln2lo = 1.90821492927058770002e-10;
  const double invln2 = 1.44269504088896338700e+00;
  const double P1 = 1.66666666666666019037e-01, P2 = -2.77777777770155933842e-03,
               P3 = 6.61375632143793436117e-05, P4 = -1.65339022054652515390e-06,
               P5 = 4.13813679705723846039e-08;
  double xc = x > 709.782712893384 ? 709.782712893384 : x;
  xc = xc < -745.2 ? -745.2 : xc;
  double k = std::nearbyint(xc * invln2);
  double hi = xc - k * ln2hi, lo = k * ln2lo, r = hi - lo;
  double z = r * r;
  double c = r - z * (P1 + z * (P2 + z * (P3 + z * (P4 + z * P5))));
  double y = 1.0 - ((lo - (r * c) / (2.0 - c)) - hi);
  // y * 2^k as two exact scalings, so that k below -1022 gives the subnormal
  double k1 = std::trunc(k * 0.5);
  double out = (y * jr_pow2(k1)) * jr_pow2(k - k1);
  out = x > 709.782712893384 ? INFINITY : out;
  out = x < -745.2 ? 0.0 : out;
  return x != x ? x : out;
}
"""


def _constant(array: np.ndarray) -> np.ndarray:
    """A constant array as C literals."""
    return np.asarray(np.vectorize(_literal, otypes=[object])(array), object)


def _literal(value) -> str:
    """A C double literal of value (bools as 0/1, integers exact)."""
    value = float(value)
    if math.isnan(value):
        return "NAN"
    if math.isinf(value):
        return "INFINITY" if value > 0 else "(-INFINITY)"
    return f"{value.hex()}" if value != 0.0 else ("-0.0" if math.copysign(1.0, value) < 0 else "0.0")


_ARITHMETIC = {"add": "+", "add_any": "+", "sub": "-", "mul": "*"}
_COMPARISON = {"lt": "<", "le": "<=", "gt": ">", "ge": ">=", "eq": "==", "ne": "!="}
_CALLS = {
    "max": "jr_max",
    "min": "jr_min",
    "exp": "jr_exp",
    "sqrt": "std::sqrt",
    "abs": "std::fabs",
    "floor": "std::floor",
    "ceil": "std::ceil",
    "rem": "std::fmod",
}
_INLINED = ("jit", "pjit", "closed_call", "core_call", "custom_jvp_call", "custom_vjp_call", "remat")
_INT32_MAX = 2**31 - 1


class _Writer:
    """Straight-line C++ for one lane: every jaxpr value is a numpy object
    array of C expressions (one per element); elementwise operations declare
    one local per element, the structural ones only rearrange names."""

    def __init__(self):
        self.lines: list[str] = []
        self._count = 0
        self._loads: dict[str, str] = {}  # input placeholder -> its load, then its local

    def local(self, expr: str) -> str:
        name = f"v{self._count}"
        self._count += 1
        self.lines.append(f"const double {name} = {expr};")
        return name

    def input(self, load: str) -> str:
        """A placeholder for an input element, loaded where it is first used
        (loads all at the top would keep every input live in a register)."""
        placeholder = f"@{len(self._loads)}@"
        self._loads[placeholder] = load
        return placeholder

    def use(self, value: str) -> str:
        """value, with an input placeholder loaded into a local."""
        load = self._loads.get(value)
        if load is None:
            return value
        if not load.startswith("v"):
            self._loads[value] = load = self.local(load)
        return load

    def run(self, closed: jex_core.ClosedJaxpr, values: list[np.ndarray]) -> list[np.ndarray]:
        """The outputs of a closed jaxpr applied to `values`."""
        jaxpr = closed.jaxpr
        env = {var: _constant(np.asarray(c)) for var, c in zip(jaxpr.constvars, closed.consts, strict=True)}
        env.update(zip(jaxpr.invars, values, strict=True))

        def read(var):
            if isinstance(var, jex_core.Literal):
                return _constant(np.asarray(var.val, var.aval.dtype))
            return env[var]

        for eqn in jaxpr.eqns:
            outs = self.eqn(eqn, [read(v) for v in eqn.invars])
            env.update(zip(eqn.outvars, outs, strict=True))
        return [read(v) for v in jaxpr.outvars]

    def eqn(self, eqn, args: list[np.ndarray]) -> list[np.ndarray]:
        name, p = eqn.primitive.name, eqn.params
        out_aval = eqn.outvars[0].aval
        if name in _INLINED:
            sub = next(p[key] for key in ("jaxpr", "call_jaxpr", "fun_jaxpr") if key in p)
            return self.run(sub if isinstance(sub, jex_core.ClosedJaxpr) else jex_core.ClosedJaxpr(sub, []), args)
        shape = out_aval.shape
        dtype = out_aval.dtype
        elementwise = self._elementwise(name, p, args, dtype)
        if elementwise is not None:
            return [elementwise]
        a = args[0] if args else None
        if name == "slice":
            strides = p["strides"] or (1,) * len(shape)
            idx = tuple(
                slice(s, e, st) for s, e, st in zip(p["start_indices"], p["limit_indices"], strides, strict=True)
            )
            return [a[idx]]
        if name in ("squeeze", "reshape"):
            return [np.reshape(a, shape)]
        if name == "broadcast_in_dim":
            expanded = np.reshape(
                a,
                [
                    a.shape[p["broadcast_dimensions"].index(d)] if d in p["broadcast_dimensions"] else 1
                    for d in range(len(shape))
                ],
            )
            return [np.broadcast_to(expanded, shape).copy()]
        if name == "concatenate":
            return [np.concatenate(args, axis=p["dimension"])]
        if name == "stack":
            return [np.stack(args, axis=p["axis"])]
        if name == "transpose":
            return [np.transpose(a, p["permutation"])]
        if name in ("copy", "copy_p"):
            return [a]
        if name in ("reduce_sum", "reduce_max", "reduce_min", "reduce_and", "reduce_or"):
            op = {
                "reduce_sum": "({} + {})",
                "reduce_max": "jr_max({}, {})",
                "reduce_min": "jr_min({}, {})",
                "reduce_and": "({} * {})",
                "reduce_or": "jr_max({}, {})",
            }[name]
            keep = [d for d in range(a.ndim) if d not in p["axes"]]
            moved = np.transpose(a, keep + list(p["axes"])).reshape(*[a.shape[d] for d in keep], -1)
            out = np.empty(moved.shape[:-1], object)
            for index in np.ndindex(out.shape):
                acc = self.use(moved[index][0])
                for term in moved[index][1:]:
                    acc = self.local(op.format(acc, self.use(term)))
                out[index] = acc
            return [out]
        raise KernelUnavailable(f"the kernel generator does not write the operation {name!r}")

    def _elementwise(self, name, p, args, dtype):
        """Every value is a double: bools 0.0 or 1.0 (so that every select
        and mask has the width of the doubles, which gcc's vectoriser needs),
        int32 values exactly."""
        kind = np.dtype(dtype)

        def each(fmt):
            shape = np.broadcast_shapes(*[a.shape for a in args])
            out = np.empty(shape, object)
            for index in np.ndindex(shape):
                operands = [self.use(a[index] if a.ndim else a[()]) for a in (np.broadcast_to(a, shape) for a in args)]
                out[index] = self.local(fmt(*operands))
            return out

        if name in _ARITHMETIC:
            return each(lambda x, y: f"({x} {_ARITHMETIC[name]} {y})")
        if name == "div":
            integer = np.issubdtype(kind, np.integer)
            return each(lambda x, y: f"std::trunc({x} / {y})" if integer else f"({x} / {y})")
        if name in _COMPARISON:
            return each(lambda x, y: f"(({x} {_COMPARISON[name]} {y}) ? 1.0 : 0.0)")
        if kind == np.bool_ and name in ("and", "or", "xor", "not"):
            logic = {"and": "({} * {})", "or": "jr_max({}, {})", "xor": "(({} != {}) ? 1.0 : 0.0)", "not": "(1.0 - {})"}
            return each(lambda *xs: logic[name].format(*xs))
        if name == "is_finite":
            return each(lambda x: f"((std::fabs({x}) <= 0x1.fffffffffffffp+1023) ? 1.0 : 0.0)")
        if name == "neg":
            return each(lambda x: f"(-{x})")
        if name in _CALLS:
            return each(lambda *xs: f"{_CALLS[name]}({', '.join(xs)})")
        if name == "round":
            method = int(p["rounding_method"])
            return each(lambda x: f"std::nearbyint({x})" if method == 1 else f"std::round({x})")
        if name == "sign":
            return each(lambda x: f"({x} > 0.0 ? 1.0 : ({x} < 0.0 ? -1.0 : {x}))")
        if name == "select_n" and len(args) == 3:
            return each(lambda c, f, t: f"(({c} != 0.0) ? {t} : {f})")
        if name == "convert_element_type":
            if kind == np.bool_:
                return each(lambda x: f"(({x} != 0.0) ? 1.0 : 0.0)")
            if np.issubdtype(kind, np.integer):  # C's truncation, within int32 (XLA saturates)
                return each(lambda x: f"jr_min(jr_max(std::trunc({x}), {-_INT32_MAX - 1}.0), {_INT32_MAX}.0)")
            return each(lambda x: x)
        if name == "integer_pow":
            return each(lambda x: self._integer_pow(x, p["y"]))
        if name == "square":
            return each(lambda x: f"({x} * {x})")
        return None

    def _integer_pow(self, x: str, y: int) -> str:
        """x**y by squaring, as jax.lax.integer_pow lowers it."""
        if y == 0:
            return "1.0"
        n, acc, base = abs(y), None, x
        while n:
            if n & 1:
                acc = base if acc is None else self.local(f"({acc} * {base})")
            n >>= 1
            if n:
                base = self.local(f"({base} * {base})")
        return f"(1.0 / {acc})" if y < 0 else acc


_DTYPES = (np.dtype(np.float64), np.dtype(np.bool_), np.dtype(np.int32))


def _source(closed: jex_core.ClosedJaxpr) -> str:
    """The C++ of the kernel, its handler named @SYMBOL@."""
    in_avals, out_avals = [v.aval for v in closed.jaxpr.invars], closed.out_avals
    for aval in [*in_avals, *out_avals]:
        if np.dtype(aval.dtype) not in _DTYPES:
            raise KernelUnavailable(f"the kernel generator takes float64, bool and int32 arrays, not {aval.dtype}")
    writer = _Writer()
    inputs = []
    # every buffer is float64 (bool and int32 values converted exactly on
    # the way in and out), as is every value inside (`_Writer._elementwise`)
    for j, aval in enumerate(in_avals):
        names = np.empty(aval.shape, object)
        for e, index in enumerate(np.ndindex(aval.shape)):
            names[index] = writer.input(f"in{j}[{e} * lanes + l]")
        inputs.append(names)
    outs = [[writer.use(x) for x in np.ravel(out)] for out in writer.run(closed, inputs)]
    # each output stored right after the line that computes it, so that it
    # need not stay live to the end of the loop body
    stores: dict[str, list[str]] = {}
    for j, out in enumerate(outs):
        for e, expr in enumerate(out):
            stores.setdefault(expr, []).append(f"out{j}[{e} * lanes + l] = {expr};")
    body = []
    for line in writer.lines:
        body.append(line)
        body += stores.pop(line.split(" ", 3)[2], [])
    body += [store for pending in stores.values() for store in pending]  # constants
    params = [f"ffi::Buffer<ffi::F64> a{j}" for j in range(len(in_avals))]
    params += [f"ffi::ResultBuffer<ffi::F64> r{j}" for j in range(len(out_avals))]
    lines = [_PRELUDE, f"static ffi::Error @SYMBOL@_impl({', '.join(params)}) {{"]
    lines.append("  const int64_t lanes = r0->dimensions().back();")
    for j in range(len(in_avals)):
        lines.append(f"  const double* __restrict in{j} = a{j}.typed_data();")
    for j in range(len(out_avals)):
        lines.append(f"  double* __restrict out{j} = r{j}->typed_data();")
    lines.append("#pragma omp simd")
    lines.append("  for (int64_t l = 0; l < lanes; ++l) {")
    lines += ["    " + line for line in body]
    lines.append("  }")
    lines.append("  return ffi::Error::Success();")
    lines.append("}")
    bind = "ffi::Ffi::Bind()" + ".Arg<ffi::Buffer<ffi::F64>>()" * len(in_avals)
    bind += ".Ret<ffi::Buffer<ffi::F64>>()" * len(out_avals)
    lines.append(f'extern "C" {{ XLA_FFI_DEFINE_HANDLER_SYMBOL(@SYMBOL@, @SYMBOL@_impl, {bind}); }}')
    return "\n".join(lines) + "\n"


def _kernel_dir() -> Path:
    return Path(os.environ.get("JAXRAIL_KERNEL_DIR", Path.home() / ".cache" / "jaxrail" / "kernels"))


def _cpu_tag() -> str:
    try:
        flags = next((line for line in Path("/proc/cpuinfo").read_text().splitlines() if line.startswith("flags")), "")
    except OSError:
        flags = ""
    return platform.machine() + flags


def _compile(source: str) -> Path:
    name = os.environ.get("CXX") or "g++"
    cxx = shutil.which(name)
    if cxx is None:
        raise KernelUnavailable(f"no C++ compiler {name!r} found (set CXX)")
    key = hashlib.sha256(
        "\n".join([source, cxx, " ".join(CXX_FLAGS), _cpu_tag(), jax.__version__]).encode()
    ).hexdigest()[:20]
    directory = _kernel_dir()
    library = directory / f"lane_{key}.so"
    if library.exists():
        return library
    try:
        directory.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=directory) as tmp:
            src = Path(tmp) / "kernel.cc"
            src.write_text(source)
            built = Path(tmp) / "kernel.so"
            cmd = [cxx, *CXX_FLAGS, "-I", jax.ffi.include_dir(), str(src), "-o", str(built)]
            done = subprocess.run(cmd, capture_output=True, text=True)
            if done.returncode != 0:
                raise KernelUnavailable(f"{cxx} failed on the generated kernel: {done.stderr.strip()[:2000]}")
            os.replace(built, library)  # atomic: a concurrent build writes the same file
    except OSError as e:  # an unwritable or missing JAXRAIL_KERNEL_DIR, a full disk
        raise KernelUnavailable(
            f"cannot build a kernel in {directory} ({e.strerror or e}); set JAXRAIL_KERNEL_DIR"
        ) from None
    return library


def _load(source: str) -> ctypes.CDLL:
    """The compiled library of `source`; a cached library that does not load
    (truncated, say) is removed and built again, once."""
    path = _compile(source)
    try:
        return ctypes.CDLL(str(path))
    except OSError:
        path.unlink(missing_ok=True)
    path = _compile(source)
    try:
        return ctypes.CDLL(str(path))
    except OSError as e:
        raise KernelUnavailable(f"cannot load the kernel {path} ({e})") from None


_REGISTERED: dict[str, str] = {}  # FFI target name -> its C++ source (to read it: print one)
_LIBRARIES: list[ctypes.CDLL] = []  # loaded libraries, kept so that none is unloaded under XLA


def lane_kernel(fn, *example):
    """A function of lanes-last arguments that computes
    `vmap(fn, in_axes=-1, out_axes=-1)` in one compiled kernel.

    fn: a pure function of one lane's arrays (pytrees allowed; float64, bool
    or int32) returning a pytree of such arrays, traced once with the
    unbatched `example` arguments (arrays or jax.ShapeDtypeStruct). The
    result takes the same arguments, each leaf with a trailing lanes axis,
    and returns fn's output with a trailing lanes axis on every leaf. Raises
    KernelUnavailable if there is no C++ compiler or fn uses an operation
    the generator does not write.
    """
    flat_example, treedef = jax.tree_util.tree_flatten(example)
    closed, out_shapes = jax.make_jaxpr(
        lambda *leaves: fn(*jax.tree_util.tree_unflatten(treedef, leaves)), return_shape=True
    )(*flat_example)
    if any(isinstance(c, jax.core.Tracer) for c in closed.consts):
        raise KernelUnavailable("the function closes over traced values; pass them as arguments")
    in_avals = [v.aval for v in closed.jaxpr.invars]
    out_flat, out_tree = jax.tree_util.tree_flatten(out_shapes)
    source = _source(closed)
    symbol = f"jaxrail_lane_{hashlib.sha256((source + ' '.join(CXX_FLAGS)).encode()).hexdigest()[:20]}"
    if symbol not in _REGISTERED:
        source = source.replace("@SYMBOL@", symbol)
        library = _load(source)
        _LIBRARIES.append(library)
        jax.ffi.register_ffi_target(symbol, jax.ffi.pycapsule(getattr(library, symbol)), platform="cpu")
        _REGISTERED[symbol] = source

    def wide(*args):
        leaves = jax.tree_util.tree_leaves(args)
        lanes = leaves[0].shape[-1]
        for x, aval in zip(leaves, in_avals, strict=True):
            if jnp.result_type(x) != aval.dtype:
                raise TypeError(f"lane_kernel: an argument of dtype {jnp.result_type(x)} where {aval.dtype} was traced")
        leaves = [
            jnp.reshape(x, (*aval.shape, lanes)).astype(jnp.float64) for x, aval in zip(leaves, in_avals, strict=True)
        ]
        result = [jax.ShapeDtypeStruct((*o.shape, lanes), jnp.float64) for o in out_flat]
        outs = jax.ffi.ffi_call(symbol, result)(*leaves)
        return jax.tree_util.tree_unflatten(out_tree, [x.astype(o.dtype) for x, o in zip(outs, out_flat, strict=True)])

    return wide
