/*
 * F28335_annmpc.cmd - linker command file of the annmpc F28335 example (TI C2000 linker, COFF
 * ABI). Add TI's DSP2833x_Headers_nonBIOS.cmd (peripheral register placement) to the project too.
 *
 * Memory map of the F28335 (SPRS439): 256K x 16 flash (sectors A..H at 0x300000), SARAM
 * M0/M1 (1K words each), L0..L7 (4K words each; L0..L3 are the code-security (CSM) protected
 * blocks, L4..L7 the ones the DMA reaches). The ranges are those of TI's F28335.cmd (C2000Ware).
 *
 * ramfuncs: code that runs from zero-wait SARAM (L0..L1), loaded in flash and copied at boot by
 * MemCopy(&RamfuncsLoadStart, &RamfuncsLoadEnd, &RamfuncsRunStart) in main.c:
 *   - the input sections "ramfuncs" and ".TI.ramfunc": the ISR (#pragma CODE_SECTION), the q32
 *     layers' assembly routines, and C2000Ware's InitFlash and DSP28x_usDelay, which TI's sources
 *     put in .TI.ramfunc with compiler 15.9 or newer and in ramfuncs before (TI's F28335.cmd picks
 *     one by __TI_COMPILER_VERSION__; this file takes both). InitFlash must run from RAM;
 *   - the ANN layers' weights (section annmpc_weights, #pragma DATA_SECTION in the generated C);
 *   - the code and const tables (tanh table, biases, vectors) of the controller the ISR runs, by
 *     object file name: annmpc_ann_q32, the default of annmpc_board.h (the first fixed-point ANN
 *     of `make firmware`). If you run another controller (ANNMPC_BOARD_CONTROLLER_*), or your
 *     firmware's annmpc_board.h names another default, change the two lines below to its name.
 *     The pattern "*NAME.*obj" matches NAME.obj and NAME.c.obj with any leading path; check in
 *     the linker's .map file that the ramfuncs output section lists that object's .text and
 *     .econst: if it does not, the controller runs from flash and the budget's "flash" column
 *     applies, not the "RAM" one.
 * .econst: the self-test's golden tables (annmpc_golden.h, in annmpc_selftest.c) are one input
 * section of about 47K words at the default 256 steps per controller (`make firmware` prints
 * the size; the self-test includes them only where it runs). Unless the compiler puts each array
 * in its own subsection (--gen_data_subsections), the linker cannot split them across ranges
 * (">>" splits between input sections only), so sectors H, G and F form one 96K-word range.
 * The ISR controller's .text and .econst run from RAM; the ISR's other callees do not unless
 * they are inlined: C2000Ware's fastRTS sinf/cosf (called each period for the reference) and
 * annmpc_isr.obj's .econst (apply_vector's table) stay in flash here. Add them to ramfuncs
 * (check the .map file) if that time matters: the budget's figures are the controller's alone.
 * The activations live on the stack in M0/M1 (a hardware network's input vector in its state,
 * ctrl.x, in .ebss: L2..L3), so the two operands of every repeated MAC come from different RAM
 * blocks. This is what the budget's "RAM" column assumes. COFF ABI, as C2000Ware's f2833x
 * support: with EABI (--abi=eabi) the sections are .const, .bss, .sysmem and .init_array and the
 * linker symbols lose their leading underscore (RamfuncsLoadStart ...), as in TI's EABI examples.
 */
MEMORY
{
PAGE 0 :   /* program */
   RAML0L1    : origin = 0x008000, length = 0x002000     /* ramfuncs (run) */
   FLASHFGH   : origin = 0x300000, length = 0x018000     /* sectors H, G, F: const data */
   FLASHE     : origin = 0x318000, length = 0x008000
   FLASHD     : origin = 0x320000, length = 0x008000     /* ramfuncs (load) */
   FLASHC     : origin = 0x328000, length = 0x008000
   FLASHB     : origin = 0x330000, length = 0x008000
   FLASHA     : origin = 0x338000, length = 0x007F80
   CSM_RSVD   : origin = 0x33FF80, length = 0x000076
   BEGIN      : origin = 0x33FFF6, length = 0x000002     /* boot to flash jumps here */
   CSM_PWL    : origin = 0x33FFF8, length = 0x000008
   ADC_CAL    : origin = 0x380080, length = 0x000009
   RESET      : origin = 0x3FFFC0, length = 0x000002
   FPUTABLES  : origin = 0x3FEBDC, length = 0x0006A0

PAGE 1 :   /* data */
   BOOT_RSVD  : origin = 0x000000, length = 0x000050
   RAMM0M1    : origin = 0x000050, length = 0x0007B0     /* stack */
   RAML2L3    : origin = 0x00A000, length = 0x002000     /* .ebss: states, PIL buffers */
   RAML4L7    : origin = 0x00C000, length = 0x004000
}

SECTIONS
{
   codestart  : > BEGIN,      PAGE = 0
   .cinit     : > FLASHA,     PAGE = 0
   .pinit     : > FLASHA,     PAGE = 0
   .text      : >> FLASHA | FLASHC | FLASHE,  PAGE = 0
   ramfuncs   : { *(ramfuncs)                 /* the ISR, annmpc_ann_q32_layers.asm */
                  *(.TI.ramfunc)              /* InitFlash, DSP28x_usDelay (compiler >= 15.9) */
                  *(annmpc_weights)           /* every generated layer's weights (DATA_SECTION) */
                  *annmpc_ann_q32.*obj (.text)      /* the ISR's controller (annmpc_board.h) */
                  *annmpc_ann_q32.*obj (.econst) }
                LOAD = FLASHD, RUN = RAML0L1,
                LOAD_START(_RamfuncsLoadStart), LOAD_END(_RamfuncsLoadEnd),
                RUN_START(_RamfuncsRunStart), PAGE = 0
   csmpasswds : > CSM_PWL,    PAGE = 0
   csm_rsvd   : > CSM_RSVD,   PAGE = 0
   .econst    : >> FLASHFGH | FLASHB, PAGE = 0     /* in flash (page 0 for the flash programmer) */
   .switch    : > FLASHA,     PAGE = 0
   .stack     : > RAMM0M1,    PAGE = 1
   .ebss      : > RAML2L3,    PAGE = 1
   .esysmem   : > RAML4L7,    PAGE = 1
   FPUmathTables : > FPUTABLES, PAGE = 0, TYPE = NOLOAD
   .reset     : > RESET,      PAGE = 0, TYPE = DSECT
   .adc_cal   : load = ADC_CAL, PAGE = 0, TYPE = NOLOAD
}
