"""Adam's step, compiled (numba): torch's bits in one pass over the state instead of ten.

`StackedAdam`'s reference step is ten torch operations over the whole (K x P) state, each a
pass through memory: for the Keras network (1.94M parameters) ~4 ms a step, 16 steps per
decision, half of the published code's update. Here each agent's row goes through in chunks
that stay in the core's caches, every operation done in turn on a chunk:

- m = fma(w1, g - m, m) and v = fma(w2 g, g, v b2): torch's lerp and addcmul, which torch's
  CPU build computes as these fused multiply-adds in its vector and scalar loops alike
  (measured: a plain multiply and add round otherwise on 4-11% of elements);
- sqrt(max(v, floor)) by MKL's vmsSqrt, the function torch.sqrt calls, taken from torch's own
  library: it is not correctly rounded (it differs from IEEE sqrt on 17-20% of float32 inputs on
  the AMD EPYC here), so no other sqrt gives its bits;
- (sqrt / c2 + eps), m / that, times the step size, subtracted: IEEE operations, the same in
  numba as in torch (no fastmath; `error_model="numpy"` lets the divisions vectorise).

That is a claim about torch's build and MKL on a CPU, not a law, so `StackedAdam` takes this
path only after checking once per process that it gives the torch operations' bits
(`optim.compiled_gives_torchs_bits`), and tests/test_agents_update_bits.py pins it against
the step as it was. Where libtorch has no vmsSqrt (a build without MKL) it is not offered.
"""

from __future__ import annotations

import ctypes
import os

import llvmlite.binding as llvm
import torch
from numba import njit, types
from numba.extending import intrinsic

# Elements per chunk: a chunk of the gradient, m, v, the parameters and the scratch (5 x 16 kB)
# stay in the first- and second-level caches from the chunk's first operation to its last.
CHUNK = 4096
# VML_HA | VML_FTZDAZ_OFF | VML_ERRMODE_IGNORE, the mode ATen calls MKL's vector functions in.
SQRT_MODE = 0x2 | 0x00140000 | 0x100
TORCH_CPU = os.path.join(os.path.dirname(torch.__file__), "lib", "libtorch_cpu.so")


def _has_mkl_sqrt() -> bool:
    try:
        return hasattr(ctypes.CDLL(TORCH_CPU), "vmsSqrt")
    except OSError:
        return False


AVAILABLE = _has_mkl_sqrt()
if AVAILABLE:  # the compiled loop links vmsSqrt by name, from torch's already loaded library
    llvm.load_library_permanently(TORCH_CPU)

_vms_sqrt = types.ExternalFunction(
    "vmsSqrt",
    types.void(
        types.int32, types.CPointer(types.float32), types.CPointer(types.float32), types.int64
    ),
)


@intrinsic
def _fma(typingctx, a, b, c):
    """a * b + c rounded once, in float32 (numba has no fma of its own before Python 3.13)."""
    signature = types.float32(types.float32, types.float32, types.float32)

    def codegen(context, builder, sig, args):
        return builder.fma(*args)

    return signature, codegen


jit = njit(cache=True, error_model="numpy")


@jit
def _moments(g, m, v, out, w1, b2, w2, floor):
    for i in range(g.shape[0]):
        gi = g[i]
        m[i] = _fma(w1, gi - m[i], m[i])
        vi = _fma(w2 * gi, gi, v[i] * b2)
        v[i] = vi
        out[i] = floor if vi < floor else vi  # torch.clamp(v, min=floor): NaN stays NaN


@jit
def _apply(p, m, root, c2, step_size, eps):
    for i in range(p.shape[0]):
        denom = root[i] / c2 + eps
        p[i] = p[i] - (m[i] / denom) * step_size


@jit
def adam_rows(p, g, m, v, rows, step_size, c2, w1, b2, w2, eps, floor, scratch):
    """One Adam step of the agents `rows` of the (K, P) float32 state p, m, v on gradient g,
    in place: agent a with step size step_size[a] and second correction's root c2[a]; v is
    raised to `floor` before its sqrt (-inf: not raised). `scratch` holds CHUNK floats."""
    n = p.shape[1]
    for a in rows:
        pa, ga, ma, va = p[a], g[a], m[a], v[a]
        for start in range(0, n, CHUNK):
            stop = min(start + CHUNK, n)
            root = scratch[: stop - start]
            _moments(ga[start:stop], ma[start:stop], va[start:stop], root, w1, b2, w2, floor)
            _vms_sqrt(stop - start, root.ctypes, root.ctypes, SQRT_MODE)
            _apply(pa[start:stop], ma[start:stop], root, c2[a], step_size[a], eps)
