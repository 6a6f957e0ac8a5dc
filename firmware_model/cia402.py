"""CiA 402 (drive profile) and CiA 301 (NMT) constants both ends of the wire agree on.

The controller side uses them to drive the power state machine over RPDO1's controlword and to
read the statusword from TPDO1; the simulated drives implement the same table.
"""

from __future__ import annotations

from enum import IntEnum


class Controlword(IntEnum):
    """Controlword commands (bit patterns of object 0x6040)."""

    DISABLE_VOLTAGE = 0x0000
    QUICK_STOP = 0x0002
    SHUTDOWN = 0x0006
    SWITCH_ON = 0x0007  # also "disable operation" from Operation enabled
    ENABLE_OPERATION = 0x000F
    FAULT_RESET = 0x0080  # acts on the rising edge of bit 7


class PowerState(IntEnum):
    """States of the CiA 402 power state machine."""

    NOT_READY_TO_SWITCH_ON = 0
    SWITCH_ON_DISABLED = 1
    READY_TO_SWITCH_ON = 2
    SWITCHED_ON = 3
    OPERATION_ENABLED = 4
    QUICK_STOP_ACTIVE = 5
    FAULT_REACTION_ACTIVE = 6
    FAULT = 7


# statusword bits (object 0x6041)
SW_READY_TO_SWITCH_ON = 1 << 0
SW_SWITCHED_ON = 1 << 1
SW_OPERATION_ENABLED = 1 << 2
SW_FAULT = 1 << 3
SW_VOLTAGE_ENABLED = 1 << 4
SW_QUICK_STOP = 1 << 5  # 1 = quick stop NOT active
SW_SWITCH_ON_DISABLED = 1 << 6
SW_WARNING = 1 << 7
SW_REMOTE = 1 << 9
SW_TARGET_REACHED = 1 << 10
SW_INTERNAL_LIMIT = 1 << 11  # internal limit active (the drive clamped the target torque this period)

# (mask, value) that identify each state in the statusword, per CiA 402
STATE_PATTERNS: tuple[tuple[PowerState, int, int], ...] = (
    (PowerState.NOT_READY_TO_SWITCH_ON, 0x4F, 0x00),
    (PowerState.SWITCH_ON_DISABLED, 0x4F, 0x40),
    (PowerState.READY_TO_SWITCH_ON, 0x6F, 0x21),
    (PowerState.SWITCHED_ON, 0x6F, 0x23),
    (PowerState.OPERATION_ENABLED, 0x6F, 0x27),
    (PowerState.QUICK_STOP_ACTIVE, 0x6F, 0x07),
    (PowerState.FAULT_REACTION_ACTIVE, 0x4F, 0x0F),
    (PowerState.FAULT, 0x4F, 0x08),
)


ZERO_TORQUE_STATES = frozenset(
    {
        PowerState.NOT_READY_TO_SWITCH_ON,
        PowerState.SWITCH_ON_DISABLED,
        PowerState.READY_TO_SWITCH_ON,
        PowerState.SWITCHED_ON,
        PowerState.FAULT,
    }
)
"""Power states in which a drive makes no torque."""


def done_stopping(statusword: int) -> bool:
    """Whether a drive that was quick-stopped reports it is done: a zero-torque state, or quick stop
    active with bit 10 (standstill reached: it holds zero velocity)."""
    state = decode_statusword(statusword)
    if state is PowerState.QUICK_STOP_ACTIVE:
        return bool(statusword & SW_TARGET_REACHED)
    return state in ZERO_TORQUE_STATES


def decode_statusword(statusword: int) -> PowerState | None:
    """The power state a statusword reports, or None for a pattern CiA 402 does not define."""
    for state, mask, value in STATE_PATTERNS:
        if statusword & mask == value:
            return state
    return None


class NmtCommand(IntEnum):
    """NMT command specifiers (CiA 301)."""

    START = 0x01
    STOP = 0x02
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


class NmtState(IntEnum):
    """NMT states as a heartbeat reports them."""

    BOOT_UP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


class EmcyCode(IntEnum):
    """CiA 301 / 402 emergency error codes the rig and the firmware use."""

    NO_ERROR = 0x0000
    COMMUNICATION = 0x8100
    HEARTBEAT = 0x8130
    RPDO_TIMEOUT = 0x8250
    SENSOR = 0x7300
    OVERCURRENT = 0x2310
    DEVICE_HARDWARE = 0x5000
    INTERNAL_SOFTWARE = 0x6100
    MANUFACTURER = 0xFF00
