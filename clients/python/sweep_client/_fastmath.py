"""numpy transcription of src/engine/fastmath.rs, bit for bit.

The engine does not call libm: exp is range reduction plus a degree-13
Taylor polynomial, tanh is built on it, and dot products use 4
accumulators in a fixed order. Only IEEE basic operations are used, each
as a separate numpy ufunc (numpy never fuses a multiply-add), so these give
the engine's bits on any machine.
"""

import numpy as np

_LN2_HI = np.uint64(0x3FE62E42FEE00000).view(np.float64)
_LN2_LO = np.uint64(0x3DEA39EF35793C76).view(np.float64)
_INV_LN2 = np.float64(1.4426950408889634)  # std::f64::consts::LOG2_E
_MAGIC = np.float64(6755399441055744.0)
_MAGIC_BITS = np.asarray(_MAGIC).view(np.uint64)
_COEFFS = [
    1.0 / 479001600.0,
    1.0 / 39916800.0,
    1.0 / 3628800.0,
    1.0 / 362880.0,
    1.0 / 40320.0,
    1.0 / 5040.0,
    1.0 / 720.0,
    1.0 / 120.0,
    1.0 / 24.0,
    1.0 / 6.0,
    0.5,
    1.0,
    1.0,
]


def exp(y):
    """e^y with y clamped to [-700, 700] (fastmath::exp)."""
    y = np.clip(np.asarray(y, dtype=np.float64), -700.0, 700.0)
    t = y * _INV_LN2 + _MAGIC
    kf = t - _MAGIC
    with np.errstate(over="ignore"):
        k = t.view(np.uint64) - _MAGIC_BITS  # wrapping, as in Rust
        scale = ((k + np.uint64(1023)) << np.uint64(52)).view(np.float64)
    r = (y - kf * _LN2_HI) - kf * _LN2_LO
    p = np.full_like(r, 1.0 / 6227020800.0)
    for c in _COEFFS:
        p = p * r + c
    return p * scale


def tanh(v):
    """sign(v) (1 - 2 / (e^{2|v|} + 1)), |v| capped at 20 (fastmath::tanh)."""
    v = np.asarray(v, dtype=np.float64)
    a = np.minimum(np.abs(v), 20.0)
    t = 1.0 - 2.0 / (exp(2.0 * a) + 1.0)
    out = np.copysign(t, v)
    return np.where(np.isnan(v), v, out)


def dot_rows(m, x):
    """fastmath::dot of every row of m with x: 4 lanes summed chunk by
    chunk, a sequential tail, then (a0 + a1) + (a2 + a3) + tail."""
    m = np.asarray(m, dtype=np.float64)
    x = np.asarray(x, dtype=np.float64)
    n = x.shape[0]
    chunks = n // 4
    acc = np.zeros((m.shape[0], 4))
    for c in range(chunks):
        acc = acc + m[:, 4 * c:4 * c + 4] * x[4 * c:4 * c + 4]
    tail = np.zeros(m.shape[0])
    for k in range(4 * chunks, n):
        tail = tail + m[:, k] * x[k]
    return (acc[:, 0] + acc[:, 1]) + (acc[:, 2] + acc[:, 3]) + tail
