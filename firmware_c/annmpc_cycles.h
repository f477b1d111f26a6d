/*
 * annmpc_cycles.h - the cycle-measurement hook of the self-test and the PIL target, one per
 * target, chosen by a macro at compile time (none defined: no measurement, every count is 0).
 *
 *   ANNMPC_CYCLES_F28335   CPU timer 1 of the TMS320F28335, counting down at SYSCLKOUT
 *                          (150 MHz on the eZdsp): unit = CPU cycles. Needs DSP2833x_Device.h.
 *                          CPU timer 1 is free unless DSP/BIOS or an RTOS owns it (C2000Ware's
 *                          DSP2833x_CpuTimers.h reserves timers 1 and 2 for them); define
 *                          ANNMPC_CYCLES_F28335_TIMER to CpuTimer0Regs then.
 *   ANNMPC_CYCLES_DWT      the DWT cycle counter of a Cortex-M3/M4/M7 (DWT_CYCCNT): unit = core
 *                          clock cycles. (The emulated Cortex-M4F of `annmpc selftest` answers
 *                          a read of DWT_CYCCNT with the number of instructions executed.)
 *   ANNMPC_CYCLES_COUNTER  the address of any free-running 32-bit up-counter (a timer register);
 *                          unit = its ticks.
 *   ANNMPC_CYCLES_HOST     POSIX clock_gettime(CLOCK_MONOTONIC): unit = nanoseconds (compile
 *                          with -D_POSIX_C_SOURCE=199309L).
 *
 * Every hook gives a 32-bit reading; ANNMPC_CYCLES_ELAPSED(t0, t1) is the ticks from t0 to t1
 * with modulo-2^32 arithmetic (one wrap-around is harmless). ANNMPC_CYCLES_START() sets the
 * counter running once, before the first reading.
 * annmpc_cycles_overhead() measures the hook's own two-read cost and annmpc_cycles_net()
 * subtracts it from an interval: the self-test and the PIL target both report net counts.
 */
#ifndef ANNMPC_CYCLES_H
#define ANNMPC_CYCLES_H

#include <stdint.h>

/* Units reported with the counts (annmpc_selftest_result.unit, the PIL handshake). */
#define ANNMPC_CYCLES_UNIT_NONE   0u
#define ANNMPC_CYCLES_UNIT_CYCLES 1u
#define ANNMPC_CYCLES_UNIT_NS     2u
#define ANNMPC_CYCLES_UNIT_TICKS  3u

#if defined(ANNMPC_CYCLES_F28335)
#include "DSP2833x_Device.h"
#ifndef ANNMPC_CYCLES_F28335_TIMER
#define ANNMPC_CYCLES_F28335_TIMER CpuTimer1Regs
#endif
/* Stop, period 0xFFFFFFFF, no prescaler (one count per SYSCLKOUT), reload, start. */
#define ANNMPC_CYCLES_START() do { \
        ANNMPC_CYCLES_F28335_TIMER.TCR.bit.TSS = 1; \
        ANNMPC_CYCLES_F28335_TIMER.PRD.all = 0xFFFFFFFFUL; \
        ANNMPC_CYCLES_F28335_TIMER.TPR.all = 0u; \
        ANNMPC_CYCLES_F28335_TIMER.TPRH.all = 0u; \
        ANNMPC_CYCLES_F28335_TIMER.TCR.bit.TRB = 1; \
        ANNMPC_CYCLES_F28335_TIMER.TCR.bit.TSS = 0; \
    } while (0)
#define ANNMPC_CYCLES_NOW() ((uint32_t)ANNMPC_CYCLES_F28335_TIMER.TIM.all)
#define ANNMPC_CYCLES_ELAPSED(t0, t1) ((uint32_t)((uint32_t)(t0) - (uint32_t)(t1)))   /* counts down */
#define ANNMPC_CYCLES_UNIT ANNMPC_CYCLES_UNIT_CYCLES

#elif defined(ANNMPC_CYCLES_DWT)
#define ANNMPC_DWT_CTRL   (*(volatile uint32_t *)0xE0001000UL)
#define ANNMPC_DWT_CYCCNT (*(volatile uint32_t *)0xE0001004UL)
#define ANNMPC_SCB_DEMCR  (*(volatile uint32_t *)0xE000EDFCUL)
/* DEMCR.TRCENA enables the DWT; DWT_CTRL.CYCCNTENA starts the counter. */
#define ANNMPC_CYCLES_START() do { \
        ANNMPC_SCB_DEMCR |= 0x01000000UL; \
        ANNMPC_DWT_CYCCNT = 0UL; \
        ANNMPC_DWT_CTRL |= 1UL; \
    } while (0)
#define ANNMPC_CYCLES_NOW() (ANNMPC_DWT_CYCCNT)
#define ANNMPC_CYCLES_ELAPSED(t0, t1) ((uint32_t)((uint32_t)(t1) - (uint32_t)(t0)))
#define ANNMPC_CYCLES_UNIT ANNMPC_CYCLES_UNIT_CYCLES

#elif defined(ANNMPC_CYCLES_COUNTER)
#define ANNMPC_CYCLES_START() ((void)0)
#define ANNMPC_CYCLES_NOW() (*(volatile const uint32_t *)(ANNMPC_CYCLES_COUNTER))
#define ANNMPC_CYCLES_ELAPSED(t0, t1) ((uint32_t)((uint32_t)(t1) - (uint32_t)(t0)))
#define ANNMPC_CYCLES_UNIT ANNMPC_CYCLES_UNIT_TICKS

#elif defined(ANNMPC_CYCLES_HOST)
#include <time.h>
static inline uint32_t annmpc_cycles_host_ns(void)
{
    struct timespec t;
    (void)clock_gettime(CLOCK_MONOTONIC, &t);
    return (uint32_t)((uint32_t)t.tv_sec * 1000000000UL + (uint32_t)t.tv_nsec);
}
#define ANNMPC_CYCLES_START() ((void)0)
#define ANNMPC_CYCLES_NOW() annmpc_cycles_host_ns()
#define ANNMPC_CYCLES_ELAPSED(t0, t1) ((uint32_t)((uint32_t)(t1) - (uint32_t)(t0)))
#define ANNMPC_CYCLES_UNIT ANNMPC_CYCLES_UNIT_NS

#else
#define ANNMPC_CYCLES_START() ((void)0)
#define ANNMPC_CYCLES_NOW() ((uint32_t)0UL)
#define ANNMPC_CYCLES_ELAPSED(t0, t1) ((uint32_t)((uint32_t)(t1) - (uint32_t)(t0)))
#define ANNMPC_CYCLES_UNIT ANNMPC_CYCLES_UNIT_NONE
#endif

/* The hook's own cost: the smallest of a few back-to-back readings (call after START). */
static inline uint32_t annmpc_cycles_overhead(void)
{
    uint32_t best = 0xFFFFFFFFUL;
    uint16_t i;
    for (i = 0u; i < 8u; i++) {
        uint32_t t0 = ANNMPC_CYCLES_NOW();
        uint32_t t1 = ANNMPC_CYCLES_NOW();
        uint32_t d = ANNMPC_CYCLES_ELAPSED(t0, t1);
        if (d < best) {
            best = d;
        }
    }
    return best;
}

/* A timed interval less the hook's own cost (0 if it was shorter). */
static inline uint32_t annmpc_cycles_net(uint32_t elapsed, uint32_t overhead)
{
    return (elapsed > overhead) ? elapsed - overhead : 0UL;
}

#endif /* ANNMPC_CYCLES_H */
