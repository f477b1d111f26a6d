/*
 * main.c - annmpc on the TMS320F28335 (eZdsp, 150 MHz): boot, copy the ramfuncs to RAM, run the
 * generated self-test with the step timed by CPU timer 1, then either serve the PIL link on
 * SCI-A (build with ANNMPC_BOOT_PIL) or run the controller in the ADC interrupt.
 *
 * CCS project (see README.md in this folder): these files, the generated folder
 * (firmware_c/generated: controllers, annmpc_selftest.c, annmpc_pil_target.c), TI's F2833x
 * headers and common sources (C2000Ware device_support/f2833x), F28335_annmpc.cmd and TI's
 * DSP2833x_Headers_nonBIOS.cmd. Predefined symbols: ANNMPC_CYCLES_F28335, ANNMPC_PIL_F28335_SCIA
 * (and ANNMPC_BOOT_PIL for a PIL session). Compiler: --float_support=fpu32 -O2 --fp_mode=relaxed.
 *
 * Watch annmpc_boot in the Expressions view: mismatches must be 0; results[i].cycles_max is the
 * worst step of controller i in CPU cycles (compare with `annmpc budget`; `annmpc selftest
 * --targets pil --port COMx` fetches the same numbers over SCI-A as JSON).
 */
#include "DSP28x_Project.h"
#include "annmpc_selftest.h"
#include "annmpc_pil_target.h"
#include "annmpc_isr.h"

/* TI linker symbols of the ramfuncs section (F28335_annmpc.cmd) */
extern Uint16 RamfuncsLoadStart;
extern Uint16 RamfuncsLoadEnd;
extern Uint16 RamfuncsRunStart;

/* The boot self-test's outcome, kept for the debugger (the only application globals). */
typedef struct {
    uint32_t mismatches;
    annmpc_selftest_result results[ANNMPC_SELFTEST_N_CONTROLLERS];
} annmpc_boot_report;

annmpc_boot_report annmpc_boot;
static annmpc_pil_target pil;          /* controller states and buffers (too big for the stack) */

int main(void)
{
    InitSysCtrl();                                 /* PLL (150 MHz), watchdog off, peripheral clocks */
    MemCopy(&RamfuncsLoadStart, &RamfuncsLoadEnd, &RamfuncsRunStart);
    InitFlash();                                   /* flash wait states (runs from RAM) */
    DINT;
    InitPieCtrl();
    IER = 0x0000;
    IFR = 0x0000;
    InitPieVectTable();

    /* the self-test: every controller against its golden vectors, the step timed by CPU timer 1 */
    annmpc_boot.mismatches = annmpc_selftest_run(&pil.selftest, annmpc_boot.results);
#if !defined(ANNMPC_BOOT_PIL)
    if (annmpc_boot.mismatches != 0UL) {
        for (;;) {
        }                                          /* the port is wrong: never switch the inverter */
    }
#endif
    /* A PIL build never configures the ePWMs: it serves the link whatever the self-test found,
     * so `annmpc selftest --targets pil` can report the mismatches. */

#if defined(ANNMPC_BOOT_PIL)
    InitSciaGpio();                                /* GPIO28/29 as SCIRXDA/SCITXDA */
    annmpc_pil_scia_init(37500000UL, 115200UL);    /* LSPCLK = SYSCLKOUT / 4 after InitSysCtrl */
    annmpc_pil_target_init(&pil);
    annmpc_pil_target_serve(&pil);                 /* never returns on the board */
#else
    annmpc_controller_setup();
    annmpc_adc_pwm_setup();
    EINT;
    ERTM;
    for (;;) {
    }
#endif
    return 0;
}
