"""CiA 402 (drives and motion control): the objects we use, the power state machine seen from the master.

The master never jumps states: each cycle it sends the one controlword that takes a drive one transition
nearer to where it wants it, and reads where the drive is from the statusword in the drive's TPDO.
"""

from __future__ import annotations

import enum

# Objects (index, subindex 0 unless noted).
ABORT_CONNECTION = 0x6007  # what the drive does when it loses us (heartbeat): 3 = quick stop
CONTROLWORD = 0x6040
STATUSWORD = 0x6041
QUICK_STOP_OPTION = 0x605A  # 6: decelerate on the quick-stop ramp, then stay in Quick Stop Active (hold)
MODES_OF_OPERATION = 0x6060
MODES_DISPLAY = 0x6061
POSITION_ACTUAL = 0x6064
FOLLOWING_ERROR_WINDOW = 0x6065
TARGET_POSITION = 0x607A
SOFTWARE_LIMITS = 0x607D  # sub 1 min, sub 2 max (counts)
QUICK_STOP_DECELERATION = 0x6085
INTERPOLATION_PERIOD = 0x60C2  # sub 1 value, sub 2 exponent of ten (s)

MODE_CSP = 8
ABORT_QUICK_STOP = 3
QUICK_STOP_HOLD = 6
DEVICE_PROFILE = 402  # low 16 bits of 0x1000

# Controlword commands (bits 0 switch on, 1 enable voltage, 2 quick stop (low = active), 3 enable operation,
# 7 fault reset on the rising edge).
CW_DISABLE_VOLTAGE = 0x0000
CW_QUICK_STOP = 0x0002
CW_SHUTDOWN = 0x0006
CW_SWITCH_ON = 0x0007
CW_ENABLE_OPERATION = 0x000F
CW_FAULT_RESET = 0x0080

SW_FOLLOWING_ERROR = 1 << 13  # in csp: the drive's own following-error window (0x6065) is exceeded


class State(enum.Enum):
    NOT_READY = "not ready to switch on"
    SWITCH_ON_DISABLED = "switch on disabled"
    READY = "ready to switch on"
    SWITCHED_ON = "switched on"
    OPERATION_ENABLED = "operation enabled"
    QUICK_STOP_ACTIVE = "quick stop active"
    FAULT_REACTION = "fault reaction active"
    FAULT = "fault"


# The drive function on (torque on the motor): what a disable must end.
ENERGISED = frozenset({State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE, State.FAULT_REACTION})


# (mask, value, state), CiA 402 table of statusword bits 0-3, 5, 6.
_DECODE = (
    (0x4F, 0x00, State.NOT_READY),
    (0x4F, 0x40, State.SWITCH_ON_DISABLED),
    (0x6F, 0x21, State.READY),
    (0x6F, 0x23, State.SWITCHED_ON),
    (0x6F, 0x27, State.OPERATION_ENABLED),
    (0x6F, 0x07, State.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, State.FAULT_REACTION),
    (0x4F, 0x08, State.FAULT),
)


def state_of(statusword: int) -> State:
    """The power state a statusword reports; a pattern outside the table reads as NOT_READY."""
    for mask, value, state in _DECODE:
        if statusword & mask == value:
            return state
    return State.NOT_READY


def towards_enabled(state: State, last_controlword: int) -> int:
    """The controlword that moves a drive one transition towards Operation Enabled.

    A fault is reset by a rising edge of bit 7, so in FAULT the reset bit toggles from cycle to cycle.
    Quick Stop Active goes straight back to Operation Enabled (transition 16, allowed by option code 6).
    """
    if state is State.FAULT:
        return CW_DISABLE_VOLTAGE if last_controlword & CW_FAULT_RESET else CW_FAULT_RESET
    if state is State.SWITCH_ON_DISABLED:
        return CW_SHUTDOWN
    if state is State.READY:
        return CW_SWITCH_ON
    if state in (State.SWITCHED_ON, State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE):
        return CW_ENABLE_OPERATION
    return CW_DISABLE_VOLTAGE  # not ready / fault reaction: the drive moves on by itself
