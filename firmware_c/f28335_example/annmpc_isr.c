/*
 * annmpc_isr.c - one generated controller in the F28335 ADC interrupt (annmpc porting example).
 *
 * Per sampling period Ts (ePWM1 SOCA starts the ADC; its end-of-sequence interrupt runs this):
 *   1. read the 12-bit ADC results, remove the offset, scale to volts and amperes;
 *   2. Clarke-transform phase quantities to alpha-beta (amplitude invariant);
 *   3. build the 8 inputs in the annmpc order, quantise them for a fixed-point controller;
 *   4. step the controller, force the three inverter legs to the chosen switch state.
 * Every plant and controller constant comes from the generated annmpc_board.h (manifest.json);
 * only the analog front end (sensor gains, channel map) is board specific and set below.
 * GPIO31 is high while the ISR runs: its pulse width on a scope is the whole ISR's time.
 */
#include <math.h>
#include <stdint.h>
#include "DSP28x_Project.h"
#include "annmpc_types.h"
#include "annmpc_board.h"
#include ANNMPC_BOARD_CONTROLLER_HEADER
#include "annmpc_isr.h"

/* This ISR applies each decision one period late (apply_vector: the legs switch at the start of
 * the next period), as every DSP that computes within the period does. Controllers built for
 * that: the hardware profile's network (make firmware PROFILE=hardware) and the FS-MPC with
 * --delay-comp. The paper's network and the FS-MPC without --delay-comp assume the decision is
 * applied at once: `annmpc sil --delay` shows what the delay costs them. */
#if !defined(ANNMPC_BOARD_CONTROLLER_DELAY_COMPENSATED) || !ANNMPC_BOARD_CONTROLLER_DELAY_COMPENSATED
#if !defined(ANNMPC_BOARD_ACCEPT_DELAY) && defined(__TI_STRICT_ANSI_MODE__) && __TI_STRICT_ANSI_MODE__
#warn "the ISR's controller was not built for a decision applied one period late: regenerate it with make firmware PROFILE=hardware (ANN) or --delay-comp (FS-MPC), or define ANNMPC_BOARD_ACCEPT_DELAY"
#elif !defined(ANNMPC_BOARD_ACCEPT_DELAY)       /* cl2000 takes #warning in its default relaxed mode, #warn under --strict_ansi (SPRU514Z 2.5.3) */
#warning "the ISR's controller was not built for a decision applied one period late: regenerate it with make firmware PROFILE=hardware (ANN) or --delay-comp (FS-MPC), or define ANNMPC_BOARD_ACCEPT_DELAY"
#endif
#endif

/* Analog front end (example values: replace them with your sensor gains). The defaults are
 * placeholders: voltages +-Vdc full scale, currents +-Vdc/5 A (100 A at 500 V); the controller's
 * declared ranges (annmpc_board.h, _V_RANGE and _I_RANGE) are what it clamps its inputs to. */
#ifndef ADC_MID
#define ADC_MID      2048.0f
#endif
#ifndef V_PER_COUNT
#define V_PER_COUNT  (ANNMPC_BOARD_VDC_V / 2048.0f)
#endif
#ifndef A_PER_COUNT
#define A_PER_COUNT  (ANNMPC_BOARD_VDC_V * 0.2f / 2048.0f)
#endif
#define SQRT3_INV    0.57735027f

/* ePWM period for Ts in TBCLK counts (TBCLK = SYSCLKOUT = 150 MHz: HSPCLKDIV and CLKDIV are set
 * to /1 below; up-count: TBPRD + 1 counts). */
#define SYSCLK_HZ    150.0e6f
#define PWM_PERIOD   ((Uint16)(ANNMPC_BOARD_TS_S * SYSCLK_HZ + 0.5f) - 1u)
/* Dead time of each leg's complementary pair, in TBCLK counts (example: 150 = 1 us): set it to
 * what your gate drivers and switches need. */
#ifndef DEAD_BAND_COUNTS
#define DEAD_BAND_COUNTS 150u
#endif
/* ADC sample-and-hold window: ACQ_PS + 1 ADC clocks (25 MHz here): set it for your sensors'
 * source impedance. */
#ifndef ADC_ACQ_PS
#define ADC_ACQ_PS 3u
#endif

static ANNMPC_BOARD_CONTROLLER_STATE ctrl;     /* the controller's memory: one instance */
static float vref_phase;                       /* reference angle, advanced by 2 pi f Ts per period */

static void clarke(float a, float b, float c, float *alpha, float *beta)
{
    *alpha = (2.0f * a - b - c) * (1.0f / 3.0f);
    *beta = (b - c) * SQRT3_INV;
}

static float adc(Uint16 result, float per_count)
{
    return ((float)(result >> 4) - ADC_MID) * per_count;     /* ADCRESULTn holds 12 bits in 15:4 */
}

#if ANNMPC_BOARD_CONTROLLER_FIXED
static int32_t quantise(float x)
{
    float q = x * ANNMPC_BOARD_CONTROLLER_INPUT_SCALE;
    if (q > 2147483520.0f) { return (int32_t)2147483520L; }
    if (q < -2147483520.0f) { return (int32_t)(-2147483520L); }
    return (int32_t)(q + ((q >= 0.0f) ? 0.5f : -0.5f));
}
#endif

/* Force each leg high (Sx = 1) or low with the action-qualifier continuous software force. The
 * force register is shadowed (AQSFRC.RLDCSF = 0, load at TBCTR = 0) and the three time bases are
 * synchronised, so the three legs switch together at the start of the next period: the one-period
 * delay the delay-compensated controllers (sil --delay) are built for. */
static void apply_vector(uint16_t index)
{
    static const uint16_t states[ANNMPC_N_VECTORS] = ANNMPC_SWITCH_STATES;
    uint16_t s = states[index];
    EPwm1Regs.AQCSFRC.bit.CSFA = (s & 4u) ? 2u : 1u;   /* 2: force high, 1: force low */
    EPwm2Regs.AQCSFRC.bit.CSFA = (s & 2u) ? 2u : 1u;
    EPwm3Regs.AQCSFRC.bit.CSFA = (s & 1u) ? 2u : 1u;   /* B outputs: complementary, from the dead band */
}

/* C2000Ware's ServiceDog, inlined here: that one runs from flash. */
static inline void service_watchdog(void)
{
    EALLOW;
    SysCtrlRegs.WDKEY = 0x0055u;
    SysCtrlRegs.WDKEY = 0x00AAu;
    EDIS;
}

#if defined(__TMS320C28XX__)
#pragma CODE_SECTION(adc_isr, "ramfuncs")
#endif
__interrupt void adc_isr(void)
{
    float in_f[ANNMPC_N_INPUTS];
#if ANNMPC_BOARD_CONTROLLER_FIXED
    int32_t in_c[ANNMPC_N_INPUTS];
    uint16_t i;
#endif
    uint16_t u;
    float sn, cs;
    GpioDataRegs.GPASET.bit.GPIO31 = 1;            /* scope: ISR start */

    /* 1-2: phase currents/voltages -> alpha-beta (example channel map) */
    clarke(adc(AdcRegs.ADCRESULT0, A_PER_COUNT), adc(AdcRegs.ADCRESULT1, A_PER_COUNT),
           adc(AdcRegs.ADCRESULT2, A_PER_COUNT), &in_f[0], &in_f[1]);       /* filter current if */
    clarke(adc(AdcRegs.ADCRESULT3, V_PER_COUNT), adc(AdcRegs.ADCRESULT4, V_PER_COUNT),
           adc(AdcRegs.ADCRESULT5, V_PER_COUNT), &in_f[2], &in_f[3]);       /* capacitor voltage vc */
    clarke(adc(AdcRegs.ADCRESULT6, A_PER_COUNT), adc(AdcRegs.ADCRESULT7, A_PER_COUNT),
           adc(AdcRegs.ADCRESULT8, A_PER_COUNT), &in_f[4], &in_f[5]);       /* load current io */
    AdcRegs.ADCTRL2.bit.RST_SEQ1 = 1;              /* results read: ready for the next SOCA */
    AdcRegs.ADCST.bit.INT_SEQ1_CLR = 1;
    /* reference in the rotation the controller was generated for (sinf/cosf: TI fastRTS) */
    sn = ANNMPC_BOARD_VREF_V * sinf(vref_phase);
    cs = ANNMPC_BOARD_VREF_V * cosf(vref_phase);
#if ANNMPC_BOARD_CONTROLLER_ROTATION_PAPER
    in_f[6] = sn;
    in_f[7] = cs;
#else
    in_f[6] = cs;
    in_f[7] = sn;
#endif
    vref_phase += ANNMPC_BOARD_DTHETA;
    if (vref_phase > ANNMPC_BOARD_TWO_PI) { vref_phase -= ANNMPC_BOARD_TWO_PI; }

    /* 3-4 */
#if ANNMPC_BOARD_CONTROLLER_FIXED
    for (i = 0u; i < ANNMPC_N_INPUTS; i++) {
        in_c[i] = quantise(in_f[i]);
    }
    u = ANNMPC_BOARD_CONTROLLER_STEP(&ctrl, in_c);
#else
    u = ANNMPC_BOARD_CONTROLLER_STEP(&ctrl, in_f);
#endif
    apply_vector(u);
    service_watchdog();

    PieCtrlRegs.PIEACK.all = PIEACK_GROUP1;
    GpioDataRegs.GPACLEAR.bit.GPIO31 = 1;          /* scope: ISR end */
}

void annmpc_controller_setup(void)
{
    ANNMPC_BOARD_CONTROLLER_INIT(&ctrl);
    vref_phase = 0.0f;
}

/* One leg: up-count over one sampling period at TBCLK = SYSCLKOUT, outputs forced low until the
 * first decision, shadowed continuous force (loaded at TBCTR = 0), active-high complementary
 * dead band on A (both edges delayed DEAD_BAND_COUNTS). */
static void setup_leg(volatile struct EPWM_REGS *pwm, Uint16 phase_load, Uint16 sync_out)
{
    pwm->TBPRD = PWM_PERIOD;
    pwm->TBPHS.half.TBPHS = 0u;
    pwm->TBCTL.bit.HSPCLKDIV = 0u;                 /* /1 (not the reset value) */
    pwm->TBCTL.bit.CLKDIV = 0u;                    /* /1 */
    pwm->TBCTL.bit.PHSEN = phase_load;
    pwm->TBCTL.bit.SYNCOSEL = sync_out ? 1u : 0u;  /* 1: TBCTR = 0, 0: pass SYNCI through */
    pwm->AQSFRC.bit.RLDCSF = 0u;                   /* force loaded from its shadow at TBCTR = 0 */
    pwm->AQCSFRC.bit.CSFA = 1u;                    /* A low, B high (vector 000) until the first decision */
    pwm->DBCTL.bit.IN_MODE = 0u;                   /* A feeds both delays */
    pwm->DBCTL.bit.POLSEL = 2u;                    /* active high complementary: B = not A */
    pwm->DBCTL.bit.OUT_MODE = 3u;                  /* both edges delayed */
    pwm->DBRED = DEAD_BAND_COUNTS;
    pwm->DBFED = DEAD_BAND_COUNTS;
    EALLOW;
    pwm->TZCTL.bit.TZA = 2u;                       /* a trip (none is configured here: add yours, */
    pwm->TZCTL.bit.TZB = 2u;                       /* TZSEL) forces both outputs low, not the reset */
    EDIS;                                          /* value's high impedance */
    pwm->TBCTR = 0u;
    pwm->TBCTL.bit.CTRMODE = 0u;                   /* up-count */
}

void annmpc_adc_pwm_setup(void)
{
    EALLOW;
    PieVectTable.ADCINT = &adc_isr;
    GpioCtrlRegs.GPADIR.bit.GPIO31 = 1;            /* the timing pin */
    EDIS;
    /* HSPCLK = 150 / (2 x 3) = 25 MHz, the ADC clock's maximum, as in TI's Example_2833xAdcSoc
     * (InitSysCtrl leaves /2: 75 MHz, and InitAdc does not divide it further) */
    EALLOW;
    SysCtrlRegs.HISPCP.all = 3u;
    EDIS;
    InitAdc();
    AdcRegs.ADCTRL1.bit.ACQ_PS = ADC_ACQ_PS;
    AdcRegs.ADCTRL1.bit.SEQ_CASC = 1;              /* cascaded: one 16-state sequencer (SEQ1 alone has 8) */
    AdcRegs.ADCMAXCONV.all = 0x0008;               /* 9 conversions (ADCRESULT0..8) */
    AdcRegs.ADCCHSELSEQ1.all = 0x3210;             /* example channel map: ADCINA0..A7, then B0 */
    AdcRegs.ADCCHSELSEQ2.all = 0x7654;
    AdcRegs.ADCCHSELSEQ3.all = 0x0008;             /* CONV08 = 8: ADCINB0 */
    AdcRegs.ADCTRL2.bit.EPWM_SOCA_SEQ1 = 1;        /* ePWM1 SOCA starts the sequence */
    AdcRegs.ADCTRL2.bit.INT_ENA_SEQ1 = 1;          /* interrupt at the end of the sequence */

    /* ePWM1..3, one per leg (gates on GPIO0..5, DSP2833x_EPwm.c): same period, up-count,
     * TBCLK = SYSCLKOUT; ePWM1 sends a sync at TBCTR = 0 and ePWM2/3 load TBPHS = 0 from it. */
    InitEPwm1Gpio();
    InitEPwm2Gpio();
    InitEPwm3Gpio();
    EALLOW;
    GpioCtrlRegs.GPAPUD.all |= 0x0000003FUL;       /* pull-ups off on GPIO0..5 (InitEPwmxGpio turns them on) */
    SysCtrlRegs.PCLKCR0.bit.TBCLKSYNC = 0;         /* hold the time bases while configuring */
    EDIS;
    setup_leg(&EPwm1Regs, 0u, 1u);                 /* master: no phase load, sync out at TBCTR = 0 */
    setup_leg(&EPwm2Regs, 1u, 0u);                 /* phase load from the sync, passed on */
    setup_leg(&EPwm3Regs, 1u, 0u);
    EPwm1Regs.ETSEL.bit.SOCASEL = 1;               /* ADC SOCA when TBCTR = 0 */
    EPwm1Regs.ETPS.bit.SOCAPRD = 1;
    EPwm1Regs.ETSEL.bit.SOCAEN = 1;
    EALLOW;
    SysCtrlRegs.PCLKCR0.bit.TBCLKSYNC = 1;         /* start the three together */
    EDIS;
    PieCtrlRegs.PIEIER1.bit.INTx6 = 1;             /* ADCINT: PIE group 1, INT6 */
    IER |= M_INT1;

    /* Watchdog (InitSysCtrl turned it off): a hung CPU would leave the last vector forced on the
     * legs; with the watchdog on it resets the device instead, and the gate pins return to GPIO
     * inputs (the gate drivers' own pull-downs must then keep the switches off). The ISR services
     * it every period; it bites after 256 WDCLK = 4.4 ms (OSCCLK 30 MHz / 512), i.e. when the
     * ADC interrupt has stopped. WDCR = 0x0028 as TI's Example_2833xWatchdog (WDCHK = 101, /1).
     * Define ANNMPC_NO_WATCHDOG to debug with breakpoints: a longer halt would reset the device. */
#if !defined(ANNMPC_NO_WATCHDOG)
    service_watchdog();
    EALLOW;
    SysCtrlRegs.WDCR = 0x0028u;
    EDIS;
#endif
}
