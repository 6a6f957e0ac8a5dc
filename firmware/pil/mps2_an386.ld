/* QEMU's mps2-an386 (Cortex-M4F): code in SSRAM1 at 0x00000000, data in SSRAM2/3 at 0x20000000. */
ENTRY(pil_reset)

MEMORY
{
    CODE (rx)  : ORIGIN = 0x00000000, LENGTH = 4M
    RAM  (rwx) : ORIGIN = 0x20000000, LENGTH = 4M
}

SECTIONS
{
    .vectors : { KEEP(*(.vectors)) } > CODE
    .text : { *(.text*) *(.rodata*) . = ALIGN(8); } > CODE
    .ARM.exidx : { *(.ARM.exidx*) } > CODE
    __data_load = LOADADDR(.data);
    .data : { . = ALIGN(8); __data_start = .; *(.data*) . = ALIGN(8); __data_end = .; } > RAM AT > CODE
    .bss (NOLOAD) : { . = ALIGN(8); __bss_start = .; *(.bss*) *(COMMON) . = ALIGN(8); __bss_end = .; } > RAM
    __stack_limit = __bss_end;
    __stack_top = ORIGIN(RAM) + LENGTH(RAM);
}
