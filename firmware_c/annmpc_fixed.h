/*
 * annmpc_fixed.h - fixed-point primitives shared by the generated controllers.
 *
 * Portable C99 that is bit-identical to the TI C28x intrinsics it maps to under
 * __TMS320C28XX__, and to the Python emulation in annmpc/codegen/qformat.py.
 *
 * Conventions
 *   - Qn: an int32_t (or int16_t) x represents x / 2^n.
 *   - Right shifts of signed values are arithmetic (floor), as on the C28x (ASR/SFR) and on
 *     every compiler we test (gcc, clang): the bit-exact tests would catch any other behaviour.
 *   - Multiplies never overflow: the generator chooses every Q format from interval bounds over
 *     the declared input range, and the inputs are clamped to that range on entry
 *     (annmpc_clamp32). Sums, the repeated MACs' included, are plain int32 additions that the same
 *     bounds prove in range; only a left shift the generator chooses saturates (annmpc_shift32). annmpc_add32/sub32 saturate for callers of this header.
 *   - Types: int is 16 bits on the C28x, so every product is formed in an explicitly cast
 *     32- or 64-bit type, and constants above 32767 carry an L suffix.
 */
#ifndef ANNMPC_FIXED_H
#define ANNMPC_FIXED_H

#include <stdint.h>

#define ANNMPC_INT32_MAX ((int32_t)2147483647L)
#define ANNMPC_INT32_MIN ((int32_t)(-2147483647L - 1L))
#define ANNMPC_INT16_MAX ((int16_t)32767)
#define ANNMPC_INT16_MIN ((int16_t)(-32767 - 1))

/* Saturate a 64-bit value to int32. */
static inline int32_t annmpc_sat32(int64_t x)
{
    if (x > (int64_t)ANNMPC_INT32_MAX) { return ANNMPC_INT32_MAX; }
    if (x < (int64_t)ANNMPC_INT32_MIN) { return ANNMPC_INT32_MIN; }
    return (int32_t)x;
}

/* Saturate a 32-bit value to int16. */
static inline int16_t annmpc_sat16(int32_t x)
{
    if (x > (int32_t)ANNMPC_INT16_MAX) { return ANNMPC_INT16_MAX; }
    if (x < (int32_t)ANNMPC_INT16_MIN) { return ANNMPC_INT16_MIN; }
    return (int16_t)x;
}

/* Clamp to [lo, hi] (the declared input range; lo <= hi). On the C28x MAXL then MINL, no branch
 * (the intrinsics __lmax / __lmin, SPRU514): what the budget charges (i32_sat); a ternary compiles
 * to compare-and-branch there. */
#if defined(__TMS320C28XX__)
#define annmpc_clamp32(x, lo, hi) ((int32_t)__lmin(__lmax((x), (lo)), (hi)))
#else
static inline int32_t annmpc_clamp32(int32_t x, int32_t lo, int32_t hi)
{
    return (x < lo) ? lo : ((x > hi) ? hi : x);
}
#endif

/* Saturating 32-bit addition and subtraction. */
static inline int32_t annmpc_add32(int32_t a, int32_t b)
{
    return annmpc_sat32((int64_t)a + (int64_t)b);
}

static inline int32_t annmpc_sub32(int32_t a, int32_t b)
{
    return annmpc_sat32((int64_t)a - (int64_t)b);
}

/*
 * (a * b) >> q with a 64-bit intermediate product, floor rounding, result truncated to 32 bits;
 * q is always a constant (the generator's shifts, 0..62).
 * On the C28x this is the compiler's inline IQmath intrinsic __IQxmpy(a, b, 32 - q), the one
 * C2000Ware's IQmathLib.h builds _IQmpyIQX(A, IQA, B, IQB) on (N = GLOBAL_Q + 32 - IQA - IQB; the
 * IQmath guide, IQNmpyIQX: "32 bits" accuracy, no rounding, ~7 cycles, its example shifts by 33):
 * IMPYL P,XT + QMPYL ACC,XT give the 64-bit product in ACC:P, and a 64-bit shift by the constant
 * (LSL64 for q < 32, ASR64 for q > 32; two where the count exceeds one immediate) leaves bits
 * q+31..q in ACC, which is this floor shift. __qmpy32 is not used: the
 * reference (c28x-costs.md) has it as an MPYXU/MPYA sequence, not this exact product. The
 * portable form would be a run-time library call on the C28x (64-bit multiply). Callers
 * guarantee that the result fits (range analysis), so the truncation never bites. Check the
 * listing (-k) for IMPYL/QMPYL and the 64-bit shift of each product.
 */
#if defined(__TMS320C28XX__)
#define annmpc_qmpy32(a, b, q) ((int32_t)__IQxmpy((a), (b), 32 - (q)))
#else
static inline int32_t annmpc_qmpy32(int32_t a, int32_t b, int q)
{
    return (int32_t)(((int64_t)a * (int64_t)b) >> q);
}
#endif

/* 16 x 16 -> 32-bit product: one MPY on the C28x, cannot overflow. */
static inline int32_t annmpc_mpy16(int16_t a, int16_t b)
{
    return (int32_t)a * (int32_t)b;
}

/* Arithmetic shift by a signed amount chosen by the generator (left if negative, saturating).
 * The left shift compares with the int32 limits shifted right instead of forming a 64-bit
 * product: no 64-bit run-time-support call on the C28x, and the multiply by 2^n is exact. */
static inline int32_t annmpc_shift32(int32_t x, int sh)
{
    int n = -sh;
    int32_t lim;
    if (sh >= 0) { return x >> sh; }
    if (n >= 31) { return (x > 0) ? ANNMPC_INT32_MAX : ((x < 0) ? ANNMPC_INT32_MIN : 0); }
    lim = ANNMPC_INT32_MAX >> n;                  /* 2^(31-n) - 1: the largest x that fits */
    if (x > lim) { return ANNMPC_INT32_MAX; }
    if (x < -lim - 1) { return ANNMPC_INT32_MIN; }
    return x * ((int32_t)1 << n);
}

#endif /* ANNMPC_FIXED_H */
