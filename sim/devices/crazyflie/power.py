"""The power switch: the radio chip's own commands (a null header 0xFF, then 0xFE and the command), cflib's PowerSwitch.

The Crazyflie's radio chip (an nRF51) handles these itself, powered while the
main processor (the STM32, which runs the firmware) is off: SYSOFF (0x02)
powers the STM32 down, SYSON (0x03) boots it, ALLOFF (0x01) powers everything
down, and RESET (0xF0, after RESET_INIT 0xFF) reboots into the firmware
(argument 1) or the bootloader (0). ``cflib.utils.power_switch.PowerSwitch``
sends them; its ``stm_power_cycle`` (SYSOFF, 1 s, SYSON) is the reboot that
clears a locked supervisor without touching the vehicle. Over UDP it waits for
a packet back after each command: the chip echoes the command.

The radio chip answers whatever peer sends them (no pilot owns the power
switch), and while the STM32 is off it is the only thing that answers.
"""

from __future__ import annotations

from sim.devices.crazyflie.crtp import NULL_HEADER

POWER_PREFIX = 0xFE
ALLOFF, SYSOFF, SYSON, RESET_INIT, RESET = 0x01, 0x02, 0x03, 0xFF, 0xF0


def power_command(datagram: bytes) -> tuple[int, bytes] | None:
    """The power-switch command a datagram carries (command, its arguments), or None if it is not one."""
    if len(datagram) >= 3 and datagram[0] == NULL_HEADER and datagram[1] == POWER_PREFIX:
        return datagram[2], bytes(datagram[3:])
    return None


def what_it_does(command: int, args: bytes) -> str | None:
    """"off", "on", "all_off", or None (RESET_INIT, or a command that does nothing to the STM32's power)."""
    if command == SYSOFF:
        return "off"
    if command == SYSON:
        return "on"
    if command == ALLOFF:
        return "all_off"
    if command == RESET:
        return "on" if args[:1] == b"\x01" else "off"  # into the firmware, or into the bootloader (no firmware runs)
    return None
