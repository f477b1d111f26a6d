/*
 * c28x_shim.h - the TI C28x compiler's intrinsics with their documented semantics, for compiling
 * and running the __TMS320C28XX__ branch of the generated C on the host (tests only; force-included
 * with -include, together with -D__TMS320C28XX__ -Wno-unknown-pragmas -fno-strict-aliasing).
 *
 *   __IQxmpy(a, b, n)  (a * b) >> (32 - n) with the exact 64-bit product, floor, truncated to 32
 *                      bits (IMPYL/QMPYL, then LSL64 #n or ASR64 #-n: IQmathLib.h's _IQmpyIQX,
 *                      the IQmath guide's IQNmpyIQX; n from -30 to 32 here);
 *   __lmax(a, b), __lmin(a, b)
 *                      MAXL / MINL: the larger / smaller of two longs (SPRU514 intrinsics);
 *   __dmac(a, b, acc1, acc2, shift)
 *                      one DMAC ACC:P,loc32,*XAR7: a and b are pairs of int16 packed in a long
 *                      (SPRU514 "__dmac": res holds the sum over int arrays of length 2N, two
 *                      products at a time); the high halves' product goes to the first
 *                      accumulator, the low halves' to the second (DMAC: ACC += MSW*MSW, P += LSW*LSW,
 *                      fir16_alt.asm); shift 0 only (the generator never shifts); 32-bit wrap;
 *   __fsat(val, max, min)
 *                      MAXF32 val,min then MINF32 val,max (SPRU514 FPU intrinsics), the C28x FPU
 *                      comparing a NaN as infinity of its sign (CMPF32: "NaN will be treated as
 *                      infinity").
 * The q32 layers' assembly routines (<prefix>_layers.asm) are linked in as tests/c28x_asm.py
 * translates them into C. The pragmas (DATA_SECTION, DATA_ALIGN, MUST_ITERATE) are ignored by gcc; the test checks that the
 * generated C puts them where TI's compiler needs them.
 */
#ifndef ANNMPC_C28X_SHIM_H
#define ANNMPC_C28X_SHIM_H
/* No #include: the shim is force-included before cffi's own preamble, which must see the system
 * headers first. The compiler's own width macros (gcc, clang) name the types, so the shim is right
 * where int is 16 bits as on the C28x (clang --target=msp430: long is the 32-bit type) as well as
 * on the 64-bit hosts the tests run the code on. */
typedef __INT16_TYPE__ shim_i16;
typedef __INT32_TYPE__ shim_i32;
typedef __UINT32_TYPE__ shim_u32;
typedef __INT64_TYPE__ shim_i64;

static inline shim_i32 shim_iqxmpy(shim_i32 a, shim_i32 b, int n)
{
    return (shim_i32)(((shim_i64)a * (shim_i64)b) >> (32 - n));
}
#define __IQxmpy(a, b, n) shim_iqxmpy((a), (b), (n))

static inline shim_i32 shim_lmax(shim_i32 a, shim_i32 b) { return (b > a) ? b : a; }     /* MAXL: ACC = max */
static inline shim_i32 shim_lmin(shim_i32 a, shim_i32 b) { return (b < a) ? b : a; }     /* MINL: ACC = min */
#define __lmax(a, b) shim_lmax((a), (b))
#define __lmin(a, b) shim_lmin((a), (b))

static inline void shim_dmac(shim_i32 a, shim_i32 b, shim_i32 *acc1, shim_i32 *acc2, int shift)
{
    shim_i16 a_hi = (shim_i16)((shim_u32)a >> 16), a_lo = (shim_i16)((shim_u32)a & 0xFFFFu);
    shim_i16 b_hi = (shim_i16)((shim_u32)b >> 16), b_lo = (shim_i16)((shim_u32)b & 0xFFFFu);
    (void)shift;
    *acc1 = (shim_i32)((shim_u32)*acc1 + (shim_u32)((shim_i32)a_hi * (shim_i32)b_hi));
    *acc2 = (shim_i32)((shim_u32)*acc2 + (shim_u32)((shim_i32)a_lo * (shim_i32)b_lo));
}
#define __dmac(a, b, acc1, acc2, shift) shim_dmac((a), (b), &(acc1), &(acc2), (shift))

static inline float shim_fsat(float v, float hi, float lo)
{
    if (v != v) {                                /* NaN: infinity of its sign */
        v = (__builtin_signbit(v) ? -__builtin_inff() : __builtin_inff());
    }
    v = (v < lo) ? lo : v;                       /* MAXF32 v, lo */
    v = (v > hi) ? hi : v;                       /* MINF32 v, hi */
    return v;
}
#define __fsat(v, hi, lo) shim_fsat((v), (hi), (lo))

#endif
