/*
 * Host shim of TI's DSP2833x_Device.h (tests only, never for a board): just the registers,
 * bit fields and macros the annmpc F28335 example uses, with the names and layouts of C2000Ware's
 * device_support/f2833x/headers/include/DSP2833x_{Adc,CpuTimers,EPwm,Gpio,PieCtrl,PieVect,Sci}.h
 * (checked against C2000Ware v26.01), so that gcc catches a misspelt register or field. Layouts
 * of the fields the example does not touch are not reproduced.
 */
#ifndef DSP2833X_DEVICE_H
#define DSP2833X_DEVICE_H
#include <stdint.h>

typedef int16_t int16;
typedef int32_t int32;
typedef uint16_t Uint16;
typedef uint32_t Uint32;

#define __interrupt
#define EALLOW ((void)0)
#define EDIS ((void)0)
#define EINT ((void)0)
#define DINT ((void)0)
#define ERTM ((void)0)
#define M_INT1 0x0001u
#define PIEACK_GROUP1 0x0001u
extern volatile Uint16 IER;
extern volatile Uint16 IFR;

/* DSP2833x_CpuTimers.h */
struct TCR_BITS { Uint16 rsvd1:4; Uint16 TSS:1; Uint16 TRB:1; Uint16 rsvd2:4; Uint16 SOFT:1; Uint16 FREE:1;
                  Uint16 rsvd3:2; Uint16 TIE:1; Uint16 TIF:1; };
union TCR_REG { Uint16 all; struct TCR_BITS bit; };
union TPR_REG { Uint16 all; };
union TPRH_REG { Uint16 all; };
union TIM_GROUP { Uint32 all; };
union PRD_GROUP { Uint32 all; };
struct CPUTIMER_REGS { union TIM_GROUP TIM; union PRD_GROUP PRD; union TCR_REG TCR; Uint16 rsvd1;
                       union TPR_REG TPR; union TPRH_REG TPRH; };
extern volatile struct CPUTIMER_REGS CpuTimer0Regs;
extern volatile struct CPUTIMER_REGS CpuTimer1Regs;
extern volatile struct CPUTIMER_REGS CpuTimer2Regs;

/* DSP2833x_Sci.h */
union SCI_ALL { Uint16 all; };
struct SCICTL1_BITS { Uint16 RXENA:1; Uint16 TXENA:1; Uint16 SLEEP:1; Uint16 TXWAKE:1; Uint16 rsvd:1; Uint16 SWRESET:1;
                      Uint16 RXERRINTENA:1; Uint16 rsvd1:9; };
union SCICTL1_REG { Uint16 all; struct SCICTL1_BITS bit; };
struct SCIRXST_BITS { Uint16 rsvd:1; Uint16 RXWAKE:1; Uint16 PE:1; Uint16 OE:1; Uint16 FE:1; Uint16 BRKDT:1;
                      Uint16 RXRDY:1; Uint16 RXERROR:1; };
union SCIRXST_REG { Uint16 all; struct SCIRXST_BITS bit; };
struct SCICTL2_BITS { Uint16 TXINTENA:1; Uint16 RXBKINTENA:1; Uint16 rsvd:4; Uint16 TXEMPTY:1; Uint16 TXRDY:1;
                      Uint16 rsvd1:8; };
union SCICTL2_REG { Uint16 all; struct SCICTL2_BITS bit; };
struct SCIRXBUF_BITS { Uint16 RXDT:8; Uint16 rsvd:6; Uint16 SCIFFPE:1; Uint16 SCIFFFE:1; };
union SCIRXBUF_REG { Uint16 all; struct SCIRXBUF_BITS bit; };
struct SCIFFTX_BITS { Uint16 TXFFIL:5; Uint16 TXFFIENA:1; Uint16 TXFFINTCLR:1; Uint16 TXFFINT:1; Uint16 TXFFST:5;
                      Uint16 TXFIFOXRESET:1; Uint16 SCIFFENA:1; Uint16 SCIRST:1; };
union SCIFFTX_REG { Uint16 all; struct SCIFFTX_BITS bit; };
struct SCIFFRX_BITS { Uint16 RXFFIL:5; Uint16 RXFFIENA:1; Uint16 RXFFINTCLR:1; Uint16 RXFFINT:1; Uint16 RXFFST:5;
                      Uint16 RXFIFORESET:1; Uint16 RXFFOVRCLR:1; Uint16 RXFFOVF:1; };
union SCIFFRX_REG { Uint16 all; struct SCIFFRX_BITS bit; };
struct SCI_REGS { union SCI_ALL SCICCR; union SCICTL1_REG SCICTL1; Uint16 SCIHBAUD; Uint16 SCILBAUD;
                  union SCICTL2_REG SCICTL2; union SCIRXST_REG SCIRXST; Uint16 SCIRXEMU; union SCIRXBUF_REG SCIRXBUF;
                  Uint16 rsvd1; Uint16 SCITXBUF; union SCIFFTX_REG SCIFFTX; union SCIFFRX_REG SCIFFRX;
                  union SCI_ALL SCIFFCT; Uint16 rsvd2; Uint16 rsvd3; union SCI_ALL SCIPRI; };
extern volatile struct SCI_REGS SciaRegs;

/* DSP2833x_Adc.h */
struct ADCTRL2_BITS { Uint16 EPWM_SOCB_SEQ2:1; Uint16 rsvd1:1; Uint16 INT_MOD_SEQ2:1; Uint16 INT_ENA_SEQ2:1;
                      Uint16 rsvd2:1; Uint16 SOC_SEQ2:1; Uint16 RST_SEQ2:1; Uint16 EXT_SOC_SEQ1:1;
                      Uint16 EPWM_SOCA_SEQ1:1; Uint16 rsvd3:1; Uint16 INT_MOD_SEQ1:1; Uint16 INT_ENA_SEQ1:1;
                      Uint16 rsvd4:1; Uint16 SOC_SEQ1:1; Uint16 RST_SEQ1:1; Uint16 EPWM_SOCB_SEQ:1; };
union ADCTRL2_REG { Uint16 all; struct ADCTRL2_BITS bit; };
struct ADCST_BITS { Uint16 INT_SEQ1:1; Uint16 INT_SEQ2:1; Uint16 SEQ1_BSY:1; Uint16 SEQ2_BSY:1;
                    Uint16 INT_SEQ1_CLR:1; Uint16 INT_SEQ2_CLR:1; Uint16 EOS_BUF1:1; Uint16 EOS_BUF2:1;
                    Uint16 rsvd1:8; };
union ADCST_REG { Uint16 all; struct ADCST_BITS bit; };
union ADC_ALL { Uint16 all; };
struct ADCTRL1_BITS { Uint16 rsvd1:4; Uint16 SEQ_CASC:1; Uint16 SEQ_OVRD:1; Uint16 CONT_RUN:1; Uint16 CPS:1;
                      Uint16 ACQ_PS:4; Uint16 SUSMOD:2; Uint16 RESET:1; Uint16 rsvd2:1; };
union ADCTRL1_REG { Uint16 all; struct ADCTRL1_BITS bit; };
struct ADC_REGS { union ADCTRL1_REG ADCTRL1; union ADCTRL2_REG ADCTRL2; union ADC_ALL ADCMAXCONV;
                  union ADC_ALL ADCCHSELSEQ1; union ADC_ALL ADCCHSELSEQ2; union ADC_ALL ADCCHSELSEQ3;
                  union ADC_ALL ADCCHSELSEQ4; union ADC_ALL ADCASEQSR;
                  Uint16 ADCRESULT0, ADCRESULT1, ADCRESULT2, ADCRESULT3, ADCRESULT4, ADCRESULT5, ADCRESULT6,
                         ADCRESULT7, ADCRESULT8, ADCRESULT9, ADCRESULT10, ADCRESULT11, ADCRESULT12,
                         ADCRESULT13, ADCRESULT14, ADCRESULT15;
                  union ADC_ALL ADCTRL3; union ADCST_REG ADCST; };
extern volatile struct ADC_REGS AdcRegs;

/* DSP2833x_EPwm.h */
struct AQCSFRC_BITS { Uint16 CSFA:2; Uint16 CSFB:2; Uint16 rsvd1:12; };
union AQCSFRC_REG { Uint16 all; struct AQCSFRC_BITS bit; };
struct TBCTL_BITS { Uint16 CTRMODE:2; Uint16 PHSEN:1; Uint16 PRDLD:1; Uint16 SYNCOSEL:2; Uint16 SWFSYNC:1;
                    Uint16 HSPCLKDIV:3; Uint16 CLKDIV:3; Uint16 PHSDIR:1; Uint16 FREE_SOFT:2; };
union TBCTL_REG { Uint16 all; struct TBCTL_BITS bit; };
struct ETSEL_BITS { Uint16 INTSEL:3; Uint16 INTEN:1; Uint16 rsvd1:4; Uint16 SOCASEL:3; Uint16 SOCAEN:1;
                    Uint16 SOCBSEL:3; Uint16 SOCBEN:1; };
union ETSEL_REG { Uint16 all; struct ETSEL_BITS bit; };
struct ETPS_BITS { Uint16 INTPRD:2; Uint16 INTCNT:2; Uint16 rsvd1:4; Uint16 SOCAPRD:2; Uint16 SOCACNT:2;
                   Uint16 SOCBPRD:2; Uint16 SOCBCNT:2; };
union ETPS_REG { Uint16 all; struct ETPS_BITS bit; };
struct TBPHS_HRPWM_REG { Uint16 TBPHSHR; Uint16 TBPHS; };
union TBPHS_HRPWM_GROUP { Uint32 all; struct TBPHS_HRPWM_REG half; };
struct AQSFRC_BITS { Uint16 ACTSFA:2; Uint16 OTSFA:1; Uint16 ACTSFB:2; Uint16 OTSFB:1; Uint16 RLDCSF:2;
                     Uint16 rsvd1:8; };
union AQSFRC_REG { Uint16 all; struct AQSFRC_BITS bit; };
struct DBCTL_BITS { Uint16 OUT_MODE:2; Uint16 POLSEL:2; Uint16 IN_MODE:2; Uint16 rsvd1:10; };
union DBCTL_REG { Uint16 all; struct DBCTL_BITS bit; };
struct TZCTL_BITS { Uint16 TZA:2; Uint16 TZB:2; Uint16 rsvd:12; };
union TZCTL_REG { Uint16 all; struct TZCTL_BITS bit; };
/* a subset of the members, in C2000Ware's order */
struct EPWM_REGS { union TBCTL_REG TBCTL; union TBPHS_HRPWM_GROUP TBPHS; Uint16 TBCTR; Uint16 TBPRD;
                   union AQSFRC_REG AQSFRC; union AQCSFRC_REG AQCSFRC; union DBCTL_REG DBCTL; Uint16 DBRED;
                   Uint16 DBFED; union TZCTL_REG TZCTL; union ETSEL_REG ETSEL; union ETPS_REG ETPS; };
extern volatile struct EPWM_REGS EPwm1Regs;
extern volatile struct EPWM_REGS EPwm2Regs;
extern volatile struct EPWM_REGS EPwm3Regs;

/* DSP2833x_SysCtrl.h */
struct PCLKCR0_BITS { Uint16 rsvd1:2; Uint16 TBCLKSYNC:1; Uint16 ADCENCLK:1; Uint16 I2CAENCLK:1;
                      Uint16 SCICENCLK:1; Uint16 rsvd2:2; Uint16 SPIAENCLK:1; Uint16 rsvd3:1; Uint16 SCIAENCLK:1;
                      Uint16 SCIBENCLK:1; Uint16 MCBSPAENCLK:1; Uint16 MCBSPBENCLK:1; Uint16 ECANAENCLK:1;
                      Uint16 ECANBENCLK:1; };
union PCLKCR0_REG { Uint16 all; struct PCLKCR0_BITS bit; };
struct HISPCP_BITS { Uint16 HSPCLK:3; Uint16 rsvd1:13; };
union HISPCP_REG { Uint16 all; struct HISPCP_BITS bit; };
struct SYS_CTRL_REGS { union HISPCP_REG HISPCP; union PCLKCR0_REG PCLKCR0; Uint16 WDKEY; Uint16 WDCR; };
extern volatile struct SYS_CTRL_REGS SysCtrlRegs;

/* DSP2833x_Gpio.h */
struct GPADAT_BITS { Uint16 GPIO0_15:16; Uint16 GPIO16_30:15; Uint16 GPIO31:1; };
union GPADAT_REG { Uint32 all; struct GPADAT_BITS bit; };
struct GPIO_DATA_REGS { union GPADAT_REG GPADAT; union GPADAT_REG GPASET; union GPADAT_REG GPACLEAR;
                        union GPADAT_REG GPATOGGLE; };
extern volatile struct GPIO_DATA_REGS GpioDataRegs;
struct GPIO_CTRL_REGS { union GPADAT_REG GPADIR; union GPADAT_REG GPAPUD; };
extern volatile struct GPIO_CTRL_REGS GpioCtrlRegs;

/* DSP2833x_PieCtrl.h, DSP2833x_PieVect.h */
struct PIEIER_BITS { Uint16 INTx1:1; Uint16 INTx2:1; Uint16 INTx3:1; Uint16 INTx4:1; Uint16 INTx5:1;
                     Uint16 INTx6:1; Uint16 INTx7:1; Uint16 INTx8:1; Uint16 rsvd:8; };
union PIEIER_REG { Uint16 all; struct PIEIER_BITS bit; };
union PIEACK_REG { Uint16 all; };
struct PIE_CTRL_REGS { union PIEACK_REG PIEACK; union PIEIER_REG PIEIER1; };
extern volatile struct PIE_CTRL_REGS PieCtrlRegs;
typedef __interrupt void (*PINT)(void);
struct PIE_VECT_TABLE { PINT ADCINT; };
extern struct PIE_VECT_TABLE PieVectTable;
#endif
