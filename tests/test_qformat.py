"""The fixed-point primitives, bit for bit: firmware_c/annmpc_fixed.h (compiled for this machine
through cffi) and its Python twins in annmpc.codegen.qformat, each against an independent closed
form in exact Python integers (floor division, explicit clamping to int32) at the edges: INT32_MIN
and MAX, 0, +-1, every shift, left shifts and products that overflow. And the Q-format choice
(q_for_bound) and constant rounding (to_fixed) against their documented contracts."""
import contextlib
import importlib.util
import io
import shutil
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

from annmpc.codegen import qformat as qf

ROOT = Path(__file__).resolve().parents[1]
HEADER_DIR = ROOT / "firmware_c"

I32_MIN, I32_MAX = -(2**31), 2**31 - 1
I16_MIN, I16_MAX = -(2**15), 2**15 - 1

# int32 edge values and a few ordinary ones (odd, even, around the powers of two)
EDGES32 = sorted({I32_MIN, I32_MIN + 1, I32_MIN + 2, -(2**30) - 1, -(2**30), -(2**16) - 1, -65536, -32769,
                  -32768, -3, -2, -1, 0, 1, 2, 3, 32767, 32768, 65535, 65536, 2**30 - 1, 2**30,
                  0x12345678, -0x2468ACE1, I32_MAX - 2, I32_MAX - 1, I32_MAX})
EDGES16 = [I16_MIN, I16_MIN + 1, -256, -2, -1, 0, 1, 2, 255, I16_MAX - 1, I16_MAX]


# ---------------------------------------------------------------- the independent closed forms
def ref_sat(x: int, lo: int = I32_MIN, hi: int = I32_MAX) -> int:
    if x > hi:
        return hi
    if x < lo:
        return lo
    return x


def ref_shift32(x: int, sh: int) -> int:
    """x / 2^sh rounded down (sh >= 0), or x * 2^-sh clamped to int32 (sh < 0)."""
    if sh >= 0:
        return x // (2**sh)                  # Python's // is floor division, like an arithmetic shift
    return ref_sat(x * 2**(-sh))


def ref_wrap32(v: int) -> int:
    """v modulo 2^32 into [-2^31, 2^31) (the C cast of an int64 to int32 on gcc/clang)."""
    v %= 2**32
    return v - 2**32 if v >= 2**31 else v


def ref_qmpy32(a: int, b: int, q: int) -> int:
    return ref_wrap32((a * b) // (2**q))


# ---------------------------------------------------------------- the header, compiled
WRAPPERS = """
int32_t t_sat32(int64_t x);
int16_t t_sat16(int32_t x);
int32_t t_clamp32(int32_t x, int32_t lo, int32_t hi);
int32_t t_add32(int32_t a, int32_t b);
int32_t t_sub32(int32_t a, int32_t b);
int32_t t_qmpy32(int32_t a, int32_t b, int q);
int32_t t_mpy16(int16_t a, int16_t b);
int32_t t_shift32(int32_t x, int sh);
int64_t t_int32_max(void);
int64_t t_int32_min(void);
int32_t t_int16_max(void);
int32_t t_int16_min(void);
"""

SOURCE = """
#include "annmpc_fixed.h"
int32_t t_sat32(int64_t x) { return annmpc_sat32(x); }
int16_t t_sat16(int32_t x) { return annmpc_sat16(x); }
int32_t t_clamp32(int32_t x, int32_t lo, int32_t hi) { return annmpc_clamp32(x, lo, hi); }
int32_t t_add32(int32_t a, int32_t b) { return annmpc_add32(a, b); }
int32_t t_sub32(int32_t a, int32_t b) { return annmpc_sub32(a, b); }
int32_t t_qmpy32(int32_t a, int32_t b, int q) { return annmpc_qmpy32(a, b, q); }
int32_t t_mpy16(int16_t a, int16_t b) { return annmpc_mpy16(a, b); }
int32_t t_shift32(int32_t x, int sh) { return annmpc_shift32(x, sh); }
int64_t t_int32_max(void) { return ANNMPC_INT32_MAX; }
int64_t t_int32_min(void) { return ANNMPC_INT32_MIN; }
int32_t t_int16_max(void) { return ANNMPC_INT16_MAX; }
int32_t t_int16_min(void) { return ANNMPC_INT16_MIN; }
"""


@pytest.fixture(scope="module")
def clib(tmp_path_factory):
    cffi = pytest.importorskip("cffi")
    if not any(shutil.which(c) for c in ("gcc", "cc", "clang")):
        pytest.skip("no C compiler")
    d = tmp_path_factory.mktemp("fixed_h")
    ffi = cffi.FFI()
    ffi.cdef(WRAPPERS)
    modname = "_annmpc_fixed_h_test"
    ffi.set_source(modname, SOURCE, include_dirs=[str(HEADER_DIR)], extra_compile_args=["-std=c99", "-O2"])
    with contextlib.redirect_stdout(io.StringIO()):
        so = ffi.compile(tmpdir=str(d), verbose=False)
    spec = importlib.util.spec_from_file_location(modname, so)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.lib


def test_c_limits_are_the_int_limits(clib):
    assert (clib.t_int32_min(), clib.t_int32_max()) == (I32_MIN, I32_MAX)
    assert (clib.t_int16_min(), clib.t_int16_max()) == (I16_MIN, I16_MAX)
    assert (qf.INT32_MIN, qf.INT32_MAX, qf.INT16_MIN, qf.INT16_MAX) == (I32_MIN, I32_MAX, I16_MIN, I16_MAX)


SAT_INPUTS = [-(2**63), -(2**40), I32_MIN - 1, I32_MIN, I32_MIN + 1, -1, 0, 1, I32_MAX - 1, I32_MAX,
              I32_MAX + 1, 2**32, 2**40, 2**63 - 1]


def test_sat32_and_sat16(clib):
    for x in SAT_INPUTS:
        assert clib.t_sat32(x) == ref_sat(x), x
        assert int(qf.sat32(np.int64(x))) == ref_sat(x), x
    np.testing.assert_array_equal(qf.sat32(np.array(SAT_INPUTS, dtype=np.int64)), [ref_sat(x) for x in SAT_INPUTS])
    s16 = [I32_MIN, -32770, I16_MIN - 1, I16_MIN, I16_MIN + 1, -1, 0, 1, I16_MAX - 1, I16_MAX, I16_MAX + 1,
           65536, I32_MAX]
    for x in s16:
        assert clib.t_sat16(x) == ref_sat(x, I16_MIN, I16_MAX), x
    np.testing.assert_array_equal(qf.sat16(np.array(s16, dtype=np.int64)), [ref_sat(x, I16_MIN, I16_MAX) for x in s16])


def test_add32_and_sub32_saturate(clib):
    for a in EDGES32:
        for b in EDGES32:
            assert clib.t_add32(a, b) == ref_sat(a + b), (a, b)
            assert clib.t_sub32(a, b) == ref_sat(a - b), (a, b)
    A, B = np.meshgrid(np.array(EDGES32, dtype=np.int64), np.array(EDGES32, dtype=np.int64))
    want = np.array([[ref_sat(int(a) + int(b)) for a, b in zip(ra, rb)] for ra, rb in zip(A, B)])
    np.testing.assert_array_equal(qf.add32(A, B), want)
    # the edges really saturate (not a vacuous comparison)
    assert clib.t_add32(I32_MAX, 1) == I32_MAX and clib.t_sub32(I32_MIN, 1) == I32_MIN
    assert clib.t_sub32(0, I32_MIN) == I32_MAX and int(qf.add32(I32_MIN, -1)) == I32_MIN


def test_clamp32(clib):
    for lo, hi in [(-5, 7), (I32_MIN, I32_MAX), (-65536, 65536), (3, 3)]:
        for x in EDGES32:
            assert clib.t_clamp32(x, lo, hi) == min(max(x, lo), hi), (x, lo, hi)


def test_shift32_right_is_floor(clib):
    """0..31: an arithmetic right shift, i.e. floor(x / 2^sh) (toward minus infinity for negatives)."""
    for sh in range(32):
        xs = np.array(EDGES32, dtype=np.int64)
        np.testing.assert_array_equal(qf.shift32(xs, sh), [ref_shift32(x, sh) for x in EDGES32], err_msg=f"sh={sh}")
        for x in EDGES32:
            assert clib.t_shift32(x, sh) == ref_shift32(x, sh), (x, sh)
    assert clib.t_shift32(-1, 31) == -1 and clib.t_shift32(-3, 1) == -2 and clib.t_shift32(I32_MIN, 31) == -1


def test_shift32_left_saturates(clib):
    """A negative shift is a left shift by -sh that saturates at the int32 limits (-1..-32: the
    int64 product stays exact)."""
    for sh in range(-32, 0):
        xs = np.array(EDGES32, dtype=np.int64)
        np.testing.assert_array_equal(qf.shift32(xs, sh), [ref_shift32(x, sh) for x in EDGES32], err_msg=f"sh={sh}")
        for x in EDGES32:
            assert clib.t_shift32(x, sh) == ref_shift32(x, sh), (x, sh)
    # just in range, just out of it, on both sides
    for c in (clib.t_shift32, lambda x, sh: int(qf.shift32(np.int64(x), sh))):
        assert c(2**29, -1) == 2**30 and c(2**30 - 1, -1) == 2**31 - 2
        assert c(2**30, -1) == I32_MAX                            # 2^31 does not fit
        assert c(-(2**30), -1) == I32_MIN                         # -2^31 does, exactly
        assert c(-(2**30) - 1, -1) == I32_MIN
        assert c(1, -31) == I32_MAX and c(-1, -31) == I32_MIN and c(-1, -32) == I32_MIN
        assert c(3, -30) == I32_MAX and c(-3, -30) == I32_MIN and c(1, -30) == 2**30
        assert c(I32_MAX, -32) == I32_MAX and c(I32_MIN, -32) == I32_MIN
        assert c(0, -32) == 0


QS = [0, 1, 2, 15, 16, 17, 30, 31, 32, 33, 47, 48, 61, 62]


def test_qmpy32_floor_and_wrap(clib):
    """(a * b) >> q with the exact 64-bit product, floor, truncated (wrapped) to 32 bits."""
    A, B = np.meshgrid(np.array(EDGES32, dtype=np.int64), np.array(EDGES32, dtype=np.int64))
    for q in QS:
        want = np.array([[ref_qmpy32(int(a), int(b), q) for a, b in zip(ra, rb)] for ra, rb in zip(A, B)])
        np.testing.assert_array_equal(qf.qmpy32(A, B, q), want, err_msg=f"q={q}")
        for a in EDGES32:
            for b in EDGES32:
                assert clib.t_qmpy32(a, b, q) == ref_qmpy32(a, b, q), (a, b, q)
    # the closed form itself at a few hand-checked points
    assert ref_qmpy32(-1, 1, 1) == -1                             # floor(-1/2), not 0
    assert ref_qmpy32(I32_MIN, I32_MIN, 62) == 1                  # 2^62 >> 62
    assert ref_qmpy32(I32_MIN, I32_MIN, 31) == I32_MIN            # 2^31 wraps to -2^31
    assert ref_qmpy32(65536, 65536, 0) == 0                       # 2^32 wraps to 0
    assert ref_qmpy32(3 << 15, 1 << 16, 0) == I32_MIN             # 3 * 2^31 wraps to -2^31
    assert ref_qmpy32(I32_MAX, I32_MAX, 32) == 2**30 - 1          # (2^31 - 1)^2 >> 32


def test_mpy16(clib):
    for a in EDGES16:
        for b in EDGES16:
            assert clib.t_mpy16(a, b) == a * b, (a, b)
    assert clib.t_mpy16(I16_MIN, I16_MIN) == 2**30


# ---------------------------------------------------------------- Q formats and constants
def ref_q_for_bound(bound: float, bits: int = 32) -> int:
    """The largest n with bound * 2^n <= 2^(bits-1) - 1, by exact rational search."""
    b, limit = Fraction(bound), 2 ** (bits - 1) - 1
    n = 200
    while b * Fraction(2) ** n > limit:
        n -= 1
    assert b * Fraction(2) ** (n + 1) > limit                     # it is the largest
    return n


def test_q_for_bound_at_the_edges():
    assert qf.q_for_bound(1.0) == 30                  # 2^31 > 2^31 - 1 >= 2^30
    assert qf.q_for_bound(0.5) == 31
    assert qf.q_for_bound(2.0) == 29
    assert qf.q_for_bound(1.0, bits=16) == 14
    assert qf.q_for_bound(1 - 2.0**-31) == 31         # (2^31 - 1) / 2^31 * 2^31 = INT32_MAX exactly: fits
    assert qf.q_for_bound(1 - 2.0**-32) == 30         # a hair more does not fit Q31
    assert qf.q_for_bound(1 - 2.0**-15, bits=16) == 15 and qf.q_for_bound(1 - 2.0**-16, bits=16) == 14
    assert qf.q_for_bound(1 + 2.0**-40) == 30
    assert qf.q_for_bound(2.0**31) == -1 and qf.q_for_bound(2.0**-10) == 40
    assert qf.q_for_bound(1.0, cap=20) == 20 and qf.q_for_bound(1.0, cap=40) == 30


@pytest.mark.parametrize("bits", [16, 17, 32])
def test_q_for_bound_is_the_largest_that_fits(bits):
    """Around every power of two from 2^-40 to 2^40: the result is the exact largest n."""
    bounds = []
    for k in range(-40, 41):
        p = 2.0**k
        bounds += [p, np.nextafter(p, 0), np.nextafter(p, np.inf), p * (1 - 2.0**-20), p * (1 + 2.0**-20),
                   p * 1.01, p * 0.75, p * (1 - 2.0 ** -(bits - 1)), p * (1 - 2.0 ** -bits)]
        # (2^(bits-1) - 1) 2^k fits exactly in Q(-k); the floats just above it do not, though
        # log2(limit / bound) rounds to -k there (what q_for_bound's guard loop corrects)
        b = (2 ** (bits - 1) - 1) * p
        for _ in range(4):
            bounds.append(b)
            b = np.nextafter(b, np.inf)
    for b in bounds:
        n = qf.q_for_bound(float(b), bits=bits)
        assert n == ref_q_for_bound(float(b), bits), (b, bits)
        assert abs(float(b)) * 2.0**n <= 2 ** (bits - 1) - 1


def ref_round_half_even(x: Fraction) -> int:
    f = x.numerator // x.denominator                  # floor
    r = x - f
    if r > Fraction(1, 2) or (r == Fraction(1, 2) and f % 2):
        return f + 1
    return f


def test_to_fixed_rounds_to_nearest_even_and_checks_the_range():
    """round(x * 2^q) (Python's round: to the nearest, ties to even), int64, refused when it does
    not fit a signed ``bits``-bit integer."""
    xs = [0.0, 0.5, 1.5, 2.5, -0.5, -1.5, -2.5, 0.49999999999999994, 1 / 3, -1 / 3, 0.1, -0.7, 3.25, 1e-9]
    for q in (0, 1, 2, 15, 16, 24, 28):            # |x| 2^28 < 2^31 for every x here
        for x in xs:
            want = ref_round_half_even(Fraction(x) * 2**q)
            assert want == round(x * 2**q)                     # the two references agree
            v = qf.to_fixed(x, q)
            assert v.dtype == np.int64 and int(v) == want, (x, q)
        v = qf.to_fixed(xs, q)
        np.testing.assert_array_equal(v, [ref_round_half_even(Fraction(x) * 2**q) for x in xs])
    assert int(qf.to_fixed(2.5, 0)) == 2 and int(qf.to_fixed(-2.5, 0)) == -2 and int(qf.to_fixed(0.75, 1)) == 2
    # the range: [-2^(bits-1), 2^(bits-1) - 1] after rounding
    assert int(qf.to_fixed(-1.0, 31)) == I32_MIN
    assert int(qf.to_fixed(1 - 2.0**-31, 31)) == I32_MAX
    with pytest.raises(ValueError, match="does not fit int32 in Q31"):
        qf.to_fixed(1.0, 31)
    with pytest.raises(ValueError, match="does not fit int32"):
        qf.to_fixed(-1 - 2.0**-30, 31)
    with pytest.raises(ValueError, match="does not fit int32"):
        qf.to_fixed([0.0, 0.25, 2.0**31], 0)                   # one element out is enough
    assert int(qf.to_fixed(32767 / 32768, 15, bits=16)) == I16_MAX
    with pytest.raises(ValueError, match="does not fit int16"):
        qf.to_fixed(1.0, 15, bits=16)
    assert int(qf.to_fixed(1.0, 15, bits=17)) == 32768
    with pytest.raises(ValueError, match="does not fit int16"):
        qf.to_fixed(32767.5, 0, bits=16)                       # rounds (to even) to 32768
    assert int(qf.to_fixed(32766.5, 0, bits=16)) == 32766      # rounds (to even) down: fits
    assert int(qf.to_fixed(-32768.5, 0, bits=16)) == I16_MIN   # ties to even: -32768 fits


@pytest.mark.parametrize("bound", [1.0, 0.3, 7.5, 400.0, 2.0**-12, 12345.678])
def test_a_bound_in_its_q_is_a_constant_that_fits(bound):
    """What the generator relies on: to_fixed(bound, q_for_bound(bound)) never raises, and the next
    Q up would not fit (for bounds whose rounding cannot hide the overflow)."""
    q = qf.q_for_bound(bound)
    assert int(qf.to_fixed(bound, q)) <= I32_MAX and int(qf.to_fixed(-bound, q)) >= I32_MIN
    assert bound * 2.0 ** (q + 1) > I32_MAX
