"""CiA 402 codes: controlword per command, statusword to state (and back), error codes to ``FaultCode``; pure.

The tables are those of ``docs/writing_a_drive.md`` section 2.2 (IEC 61800-7-201). The master
uses :func:`controlword` and :func:`decode_statusword`; the drive node uses
:func:`statusword` and :func:`command_from_controlword`. Error codes are CiA 301 / CiA 402
emergency codes (``0x603F`` and the EMCY frame).
"""

from __future__ import annotations

from servo_loop.drive import DriveCommand, DriveState, FaultCode

S, C = DriveState, DriveCommand

# ---------------------------------------------------------------------------------- controlword (0x6040)
CW_FAULT_RESET = 0x0080
CONTROLWORD = {
    C.SHUTDOWN: 0x0006,
    C.SWITCH_ON: 0x0007,
    C.ENABLE_OPERATION: 0x000F,
    C.DISABLE_OPERATION: 0x0007,
    C.DISABLE_VOLTAGE: 0x0000,
    C.QUICK_STOP: 0x0002,
    C.FAULT_RESET: CW_FAULT_RESET,  # the rising edge of bit 7; the master returns to 0x0000 afterwards
}


def controlword(cmd: DriveCommand) -> int:
    """The controlword that commands ``cmd``."""
    return CONTROLWORD[DriveCommand(cmd)]


def command_from_controlword(cw: int, previous_cw: int, state: DriveState) -> DriveCommand | None:
    """What a drive in ``state`` does with controlword ``cw`` (the device-control commands of CiA 402).

    Returns the contract's command, or None for "no transition": a controlword is a level,
    so the same command held steady, and values the table gives no meaning to, change
    nothing. A fault reset is the rising edge of bit 7. ``0x0007`` is SWITCH_ON, and
    DISABLE_OPERATION when the drive is enabled (transition 5); ``0x000F`` from
    READY_TO_SWITCH_ON is handled by the caller as SWITCH_ON then ENABLE_OPERATION (3 + 4).
    """
    cw &= 0xFFFF
    if cw & CW_FAULT_RESET and not previous_cw & CW_FAULT_RESET:
        return C.FAULT_RESET
    if cw & CW_FAULT_RESET:
        return None  # bit 7 held high: nothing more until it falls
    if cw & 0x0002 == 0:
        return C.DISABLE_VOLTAGE  # xxxx xx0x
    if cw & 0x0006 == 0x0002:
        return C.QUICK_STOP  # xxxx x01x
    low = cw & 0x000F
    if low in (0x0006, 0x000E):
        return C.SHUTDOWN  # xxxx x110
    if low == 0x0007:
        return C.DISABLE_OPERATION if state == S.OPERATION_ENABLED else C.SWITCH_ON
    if low == 0x000F:
        return C.ENABLE_OPERATION
    return None


# ---------------------------------------------------------------------------------- statusword (0x6041)
SW_VOLTAGE_ENABLED = 0x0010
SW_REMOTE = 0x0200  # the controlword is processed (bus control)
SW_TARGET_USED = 0x1000  # CST: the target torque is used as input
_SW_STATE = {
    S.NOT_READY_TO_SWITCH_ON: 0x0000,
    S.SWITCH_ON_DISABLED: 0x0040,
    S.READY_TO_SWITCH_ON: 0x0021 | SW_VOLTAGE_ENABLED,
    S.SWITCHED_ON: 0x0023 | SW_VOLTAGE_ENABLED,
    S.OPERATION_ENABLED: 0x0027 | SW_VOLTAGE_ENABLED | SW_TARGET_USED,
    S.QUICK_STOP_ACTIVE: 0x0007 | SW_VOLTAGE_ENABLED,
    S.FAULT_REACTION_ACTIVE: 0x000F,
    S.FAULT: 0x0008,
}
# (mask, value, state), tried in order
_DECODE = (
    (0x004F, 0x0000, S.NOT_READY_TO_SWITCH_ON),
    (0x004F, 0x0040, S.SWITCH_ON_DISABLED),
    (0x006F, 0x0021, S.READY_TO_SWITCH_ON),
    (0x006F, 0x0023, S.SWITCHED_ON),
    (0x006F, 0x0027, S.OPERATION_ENABLED),
    (0x006F, 0x0007, S.QUICK_STOP_ACTIVE),
    (0x004F, 0x000F, S.FAULT_REACTION_ACTIVE),
    (0x004F, 0x0008, S.FAULT),
)


def statusword(state: DriveState) -> int:
    """The statusword a drive in ``state`` reports (with the remote bit)."""
    return _SW_STATE[DriveState(state)] | SW_REMOTE


def decode_statusword(sw: int) -> DriveState | None:
    """The state a statusword shows; None for a value the table does not define."""
    for mask, value, state in _DECODE:
        if sw & mask == value:
            return state
    return None


# the order of "least enabled first": the drive's state is that of its least enabled axis
_RANK = {S.FAULT: 0, S.FAULT_REACTION_ACTIVE: 1, S.NOT_READY_TO_SWITCH_ON: 2, S.SWITCH_ON_DISABLED: 3,
         S.READY_TO_SWITCH_ON: 4, S.SWITCHED_ON: 5, S.QUICK_STOP_ACTIVE: 6, S.OPERATION_ENABLED: 7}


def least_enabled(states) -> DriveState:
    """The least enabled of several axes' states (any FAULT is FAULT; enabled only if all are)."""
    return min(states, key=_RANK.__getitem__)


# ---------------------------------------------------------------------------------- error codes
EMCY_NO_ERROR = 0x0000
EMCY_OVER_CURRENT = 0x2310
EMCY_INTERNAL = 0x6100  # device software, internal
EMCY_ENCODER = 0x7305  # incremental sensor 1 fault
EMCY_COMMUNICATION = 0x8100  # monitoring, communication (the node's SYNC loss)
EMCY_HEARTBEAT = 0x8130  # node guarding or heartbeat error (the node's consumer timed out)
EMCY_FOLLOWING_ERROR = 0x8611
EMCY_REFERENCE_LIMIT = 0x8612  # a leg at its end stop (over-travel)

_CODE_OF_FAULT = {
    FaultCode.NONE: EMCY_NO_ERROR,
    FaultCode.OVER_TRAVEL: EMCY_REFERENCE_LIMIT,
    FaultCode.FOLLOWING_ERROR: EMCY_FOLLOWING_ERROR,
    FaultCode.ENCODER: EMCY_ENCODER,
    FaultCode.OVER_CURRENT: EMCY_OVER_CURRENT,
    FaultCode.COMMUNICATION: EMCY_COMMUNICATION,
    FaultCode.INJECTED: EMCY_FOLLOWING_ERROR,  # the node's test hook raises a following error
    FaultCode.INTERNAL: EMCY_INTERNAL,
}

# error register 0x1001 bits
ERR_GENERIC, ERR_CURRENT, ERR_COMMUNICATION, ERR_PROFILE = 0x01, 0x02, 0x10, 0x20


def emcy_code(fault: FaultCode) -> int:
    """The emergency error code a drive reports for ``fault``."""
    return _CODE_OF_FAULT[FaultCode(fault)]


def error_register(code: int) -> int:
    """The error register (0x1001) that goes with emergency code ``code``."""
    if code & 0xFF00 == 0:
        return 0
    reg = ERR_GENERIC
    if code & 0xF000 == 0x2000:
        reg |= ERR_CURRENT
    if code & 0xFF00 == 0x8100:
        reg |= ERR_COMMUNICATION
    if code & 0xFF00 in (0x8400, 0x8500, 0x8600, 0x8700):
        reg |= ERR_PROFILE
    return reg


_EMCY_TEXT = {
    EMCY_OVER_CURRENT: "over-current",
    EMCY_INTERNAL: "internal (device software)",
    EMCY_ENCODER: "encoder (incremental sensor 1)",
    EMCY_COMMUNICATION: "communication (the node lost the master's SYNC)",
    EMCY_HEARTBEAT: "heartbeat (the node lost the master's heartbeat)",
    EMCY_FOLLOWING_ERROR: "following error",
    EMCY_REFERENCE_LIMIT: "reference limit (a leg at its end stop)",
}
_EMCY_CLASS_TEXT = {0x1000: "generic", 0x2000: "current", 0x3000: "voltage", 0x4000: "temperature",
                    0x5000: "device hardware", 0x6000: "device software", 0x7000: "additional modules",
                    0x8000: "monitoring", 0x9000: "external error", 0xF000: "additional functions",
                    0xFF00: "device specific"}


def emcy_text(code: int) -> str:
    """A short name of an emergency error code (CiA 301 / CiA 402), for summaries."""
    code &= 0xFFFF
    if code in _EMCY_TEXT:
        return _EMCY_TEXT[code]
    if code & 0xFF00 == 0:
        return "no error"
    if code & 0xFF00 == 0xFF00:
        return _EMCY_CLASS_TEXT[0xFF00]
    return _EMCY_CLASS_TEXT.get(code & 0xF000, "unknown")


def fault_from_code(code: int) -> FaultCode:
    """``FaultCode`` for a CiA 301 / 402 error code (0x603F, EMCY); check your drive's manual."""
    code &= 0xFFFF
    if code & 0xFF00 == 0:
        return FaultCode.NONE
    if code == EMCY_FOLLOWING_ERROR:
        return FaultCode.FOLLOWING_ERROR
    if code == EMCY_REFERENCE_LIMIT:
        return FaultCode.OVER_TRAVEL
    if code & 0xF000 == 0x2000:
        return FaultCode.OVER_CURRENT
    if code & 0xFF00 == 0x7300:
        return FaultCode.ENCODER
    if code & 0xFF00 == 0x8100:
        return FaultCode.COMMUNICATION
    return FaultCode.INTERNAL
