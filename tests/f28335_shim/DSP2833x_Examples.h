/* Host shim of TI's DSP2833x_Examples.h / DSP2833x_GlobalPrototypes.h (tests only): the
 * C2000Ware device_support/f2833x functions the annmpc example calls, by their TI names. */
#ifndef DSP2833X_EXAMPLES_H
#define DSP2833X_EXAMPLES_H
void InitSysCtrl(void);
void InitPieCtrl(void);
void InitPieVectTable(void);
void InitFlash(void);
void InitAdc(void);
void InitSciaGpio(void);
void InitEPwm1Gpio(void);
void InitEPwm2Gpio(void);
void InitEPwm3Gpio(void);
void MemCopy(Uint16 *SourceAddr, Uint16 *SourceEndAddr, Uint16 *DestAddr);
#endif
