/* QEMU's netduinoplus2 (an STM32F405), for the `qemu` image only: the same
   flash and main SRAM as the e-puck2's STM32F407 (memory.x), but QEMU models
   no core-coupled RAM at 0x10000000, where a stack locks up at its first push.
   The stack takes the bottom 64 KiB of QEMU's 192 KiB of SRAM instead, and the
   data the 128 KiB above it, the size memory.x gives it: an overflow still runs
   off the stack's bottom into unmapped memory (below 0x20000000) and faults,
   as it does on the robot, instead of writing over the plan buffers.
   The top 16 bytes of SRAM are no region's: the host writes words there
   before the first instruction (QEMU's `-device loader`), which neither the
   start-up code nor the firmware touches; the first is the time scale
   (src/qemu.rs, `TIME_SCALE_ADDR`). The data keeps 128 KiB less those 16. */
MEMORY
{
  FLASH : ORIGIN = 0x08000000, LENGTH = 768K
  STACK : ORIGIN = 0x20000000, LENGTH = 64K
  RAM   : ORIGIN = 0x20010000, LENGTH = 128K - 16
  HOST_WORDS : ORIGIN = 0x2002FFF0, LENGTH = 16
}

_stack_start = ORIGIN(STACK) + LENGTH(STACK);
_stack_end = ORIGIN(STACK);
