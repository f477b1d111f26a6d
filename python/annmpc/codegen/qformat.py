"""Q-format selection from interval bounds, and numpy twins of firmware_c/annmpc_fixed.h.

Every emulated primitive is written to match the C bit for bit: floor shifts, saturation at the
same points, int64 intermediates only where the C has them.
"""
from __future__ import annotations

import math

import numpy as np

INT32_MAX = 2**31 - 1
INT32_MIN = -(2**31)
INT16_MAX = 2**15 - 1
INT16_MIN = -(2**15)


def q_for_bound(bound: float, bits: int = 32, cap: int | None = None) -> int:
    """Largest n such that bound * 2^n fits a signed ``bits``-bit integer."""
    limit = 2 ** (bits - 1) - 1
    if bound <= 0:
        n = bits - 2
    else:
        n = int(math.floor(math.log2(limit / bound)))
        while bound * 2.0 ** n > limit:       # guard log2 rounding
            n -= 1
    return n if cap is None else min(n, cap)


def to_fixed(x, q: int, bits: int = 32) -> np.ndarray:
    """round(x * 2^q) as int64, checked to fit ``bits`` bits (a generator bug otherwise)."""
    v = np.rint(np.asarray(x, dtype=float) * 2.0 ** q).astype(np.int64)
    lim = 2 ** (bits - 1)
    if np.any(v >= lim) or np.any(v < -lim):
        raise ValueError(f"constant does not fit int{bits} in Q{q}")
    return v


def sat32(x):
    return np.clip(x, INT32_MIN, INT32_MAX).astype(np.int64)


def sat16(x):
    return np.clip(x, INT16_MIN, INT16_MAX).astype(np.int64)


def qmpy32(a, b, q: int):
    """annmpc_qmpy32: (a*b) >> q, int64 product (exact in numpy int64 for int32 operands),
    truncated to int32 (wrap, as the C cast; callers guarantee it fits)."""
    p = (np.asarray(a, dtype=np.int64) * np.asarray(b, dtype=np.int64)) >> q
    return ((p + 2**31) % 2**32) - 2**31


def add32(a, b):
    return sat32(np.asarray(a, dtype=np.int64) + np.asarray(b, dtype=np.int64))


def shift32(x, sh: int):
    x = np.asarray(x, dtype=np.int64)
    return x >> sh if sh >= 0 else sat32(x * (1 << -sh))


def c_int(v: int, bits: int = 32) -> str:
    """A C literal for an integer constant, portable to 16-bit int (L suffix above 32767)."""
    v = int(v)
    if bits == 16:
        return f"{v}" if v != INT16_MIN else "(-32767 - 1)"
    if v == INT32_MIN:
        return "(-2147483647L - 1L)"
    return f"{v}L" if abs(v) > 32767 else f"{v}"


FLOAT32_LIMIT = 3.4028234e38    # the largest |x| c_float writes (float32's max is 3.40282347e38)


def float32_fits(x) -> np.ndarray:
    """Elementwise: ``x`` is a number :func:`c_float` writes (finite, |x| <= FLOAT32_LIMIT)."""
    x = np.asarray(x, dtype=float)
    return np.isfinite(x) & (np.abs(x) <= FLOAT32_LIMIT)


def c_float(x: float) -> str:
    """A float literal that round-trips float32 exactly."""
    if not (math.isfinite(x) and abs(x) <= FLOAT32_LIMIT):
        raise ValueError(f"constant {float(x):.6g} is not representable as float32")
    s = str(np.float32(x))            # shortest decimal that round-trips float32
    if "e" not in s and "." not in s:
        s += ".0"
    return s + "f"
