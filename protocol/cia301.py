"""CANopen application layer (CiA 301) constants this project's bus uses.

Owns the predefined connection set of docs/design.md (COB-IDs per node), NMT commands and states,
SDO command specifiers and abort codes, EMCY error codes and error-register bits, and the
transmission-type ranges of PDOs. Data only; no behaviour beyond tiny pure helpers.
"""

from __future__ import annotations

from enum import IntEnum

__all__ = [
    "NMT", "SYNC", "EMCY", "TPDO1", "RPDO1", "TPDO2", "RPDO2", "TPDO3", "RPDO3", "TPDO4",
    "RPDO4", "SDO_TX", "SDO_RX", "HEARTBEAT", "cob_id", "split_cob_id",
    "NmtCommand", "NmtState", "SdoCs", "Abort", "ABORT_TEXT", "Emcy", "ErrorRegister",
    "COB_INVALID", "COB_NO_RTR", "COB_EXTENDED", "EMCY_REGISTER", "EMCY_TEXT", "emcy_text",
    "SYNC_TYPES_MAX", "TT_EVENT_MANUFACTURER", "TT_EVENT_PROFILE", "valid_transmission_type",
]

# Function codes (bits 7-10 of an 11-bit id); the node id is added.
NMT = 0x000
SYNC = 0x080
EMCY = 0x080
TPDO1 = 0x180
RPDO1 = 0x200
TPDO2 = 0x280
RPDO2 = 0x300
TPDO3 = 0x380
RPDO3 = 0x400
TPDO4 = 0x480
RPDO4 = 0x500
SDO_TX = 0x580  # server -> client
SDO_RX = 0x600  # client -> server
HEARTBEAT = 0x700

COB_INVALID = 1 << 31  # PDO / EMCY COB-ID bit: object does not exist / is not valid
COB_NO_RTR = 1 << 30
COB_EXTENDED = 1 << 29


def cob_id(function: int, node_id: int) -> int:
    """The 11-bit COB-ID of ``function`` for ``node_id`` (1..127)."""
    if not 1 <= node_id <= 127:
        raise ValueError(f"node id must be 1..127, got {node_id}")
    return function + node_id


def split_cob_id(can_id: int) -> tuple[int, int]:
    """(function code, node id) of an 11-bit id."""
    return can_id & 0x780, can_id & 0x7F


class NmtCommand(IntEnum):
    START = 0x01
    STOP = 0x02
    PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


class NmtState(IntEnum):
    """NMT states as the heartbeat carries them."""

    BOOTUP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


class SdoCs:
    """SDO command specifiers (bits 5-7 of byte 0) and flags."""

    # client -> server (ccs)
    DOWNLOAD_SEGMENT = 0
    INITIATE_DOWNLOAD = 1
    INITIATE_UPLOAD = 2
    UPLOAD_SEGMENT = 3
    ABORT = 4
    BLOCK_UPLOAD = 5
    BLOCK_DOWNLOAD = 6
    # server -> client (scs)
    S_UPLOAD_SEGMENT = 0
    S_DOWNLOAD_SEGMENT = 1
    S_INITIATE_UPLOAD = 2
    S_INITIATE_DOWNLOAD = 3
    # flags
    TOGGLE = 0x10
    EXPEDITED = 0x02
    SIZE = 0x01
    LAST = 0x01  # "c" bit of a segment: no more segments


class Abort(IntEnum):
    """SDO abort codes (CiA 301 table 22)."""

    TOGGLE = 0x05030000
    TIMEOUT = 0x05040000
    COMMAND = 0x05040001
    OUT_OF_MEMORY = 0x05040005
    UNSUPPORTED_ACCESS = 0x06010000
    WRITE_ONLY = 0x06010001
    READ_ONLY = 0x06010002
    NO_OBJECT = 0x06020000
    NOT_MAPPABLE = 0x06040041
    PDO_LENGTH = 0x06040042
    INCOMPATIBLE = 0x06040043
    HARDWARE = 0x06060000
    LENGTH = 0x06070010
    LENGTH_HIGH = 0x06070012
    LENGTH_LOW = 0x06070013
    NO_SUBINDEX = 0x06090011
    VALUE_INVALID = 0x06090030
    VALUE_HIGH = 0x06090031
    VALUE_LOW = 0x06090032
    GENERAL = 0x08000000
    STORE = 0x08000020
    STORE_LOCAL = 0x08000021
    STORE_STATE = 0x08000022
    NO_DATA = 0x08000024


ABORT_TEXT: dict[Abort, str] = {
    Abort.TOGGLE: "toggle bit not alternated",
    Abort.TIMEOUT: "SDO protocol timed out",
    Abort.COMMAND: "client/server command specifier not valid or unknown",
    Abort.OUT_OF_MEMORY: "out of memory",
    Abort.UNSUPPORTED_ACCESS: "unsupported access to an object",
    Abort.WRITE_ONLY: "attempt to read a write only object",
    Abort.READ_ONLY: "attempt to write a read only object",
    Abort.NO_OBJECT: "object does not exist in the object dictionary",
    Abort.NOT_MAPPABLE: "object cannot be mapped to the PDO",
    Abort.PDO_LENGTH: "number and length of the objects to be mapped would exceed PDO length",
    Abort.INCOMPATIBLE: "general parameter incompatibility",
    Abort.HARDWARE: "access failed due to a hardware error",
    Abort.LENGTH: "data type does not match, length of service parameter does not match",
    Abort.LENGTH_HIGH: "data type does not match, length of service parameter too high",
    Abort.LENGTH_LOW: "data type does not match, length of service parameter too low",
    Abort.NO_SUBINDEX: "sub-index does not exist",
    Abort.VALUE_INVALID: "invalid value for parameter",
    Abort.VALUE_HIGH: "value of parameter written too high",
    Abort.VALUE_LOW: "value of parameter written too low",
    Abort.GENERAL: "general error",
    Abort.STORE: "data cannot be transferred or stored to the application",
    Abort.STORE_LOCAL: "data cannot be transferred because of local control",
    Abort.STORE_STATE: "data cannot be transferred because of the present device state",
    Abort.NO_DATA: "no data available",
}


class Emcy(IntEnum):
    """EMCY error codes this drive sends (CiA 301 table 21, CiA 402 additions)."""

    RESET = 0x0000  # error reset / no error
    OVER_TEMPERATURE = 0x4310  # excess temperature, drive
    HEARTBEAT = 0x8130  # life guard / heartbeat error
    COMMUNICATION = 0x8100  # left NMT operational while the power stage was enabled
    PDO_LENGTH = 0x8210  # PDO not processed due to length error
    PDO_LENGTH_EXCEEDED = 0x8220
    SYNC_LENGTH = 0x8240  # unexpected SYNC data length
    RPDO_TIMEOUT = 0x8250
    OVER_SPEED = 0x8400  # velocity (speed controller) error: over-speed
    FOLLOWING_ERROR = 0x8611
    SYNC_LOSS = 0x8700  # sync controller: no SYNC within 1.5 cycle periods


class ErrorRegister:
    """0x1001 bits."""

    GENERIC = 1 << 0
    CURRENT = 1 << 1
    VOLTAGE = 1 << 2
    TEMPERATURE = 1 << 3
    COMMUNICATION = 1 << 4
    PROFILE = 1 << 5
    MANUFACTURER = 1 << 7


EMCY_REGISTER: dict[Emcy, int] = {
    Emcy.OVER_TEMPERATURE: ErrorRegister.TEMPERATURE,
    Emcy.HEARTBEAT: ErrorRegister.COMMUNICATION,
    Emcy.COMMUNICATION: ErrorRegister.COMMUNICATION,
    Emcy.PDO_LENGTH: ErrorRegister.COMMUNICATION,
    Emcy.PDO_LENGTH_EXCEEDED: ErrorRegister.COMMUNICATION,
    Emcy.SYNC_LENGTH: ErrorRegister.COMMUNICATION,
    Emcy.RPDO_TIMEOUT: ErrorRegister.COMMUNICATION,
    Emcy.OVER_SPEED: ErrorRegister.PROFILE,
    Emcy.FOLLOWING_ERROR: ErrorRegister.PROFILE,
    Emcy.SYNC_LOSS: ErrorRegister.COMMUNICATION | ErrorRegister.PROFILE,
}


EMCY_TEXT: dict[Emcy, str] = {
    Emcy.RESET: "error reset",
    Emcy.OVER_TEMPERATURE: "excess temperature, drive",
    Emcy.HEARTBEAT: "heartbeat lost",
    Emcy.COMMUNICATION: "left NMT operational with the power stage on",
    Emcy.PDO_LENGTH: "PDO not processed: length error",
    Emcy.PDO_LENGTH_EXCEEDED: "PDO length exceeded",
    Emcy.SYNC_LENGTH: "unexpected SYNC data length",
    Emcy.RPDO_TIMEOUT: "RPDO timeout",
    Emcy.OVER_SPEED: "over-speed",
    Emcy.FOLLOWING_ERROR: "following error",
    Emcy.SYNC_LOSS: "SYNC lost",
}


def emcy_text(code: int) -> str:
    """The meaning of an EMCY error code ("manufacturer-specific" if not one of ours)."""
    try:
        return EMCY_TEXT[Emcy(code)]
    except ValueError:
        return "unknown error code"


# PDO transmission types (0x14xx:02 / 0x18xx:02).
SYNC_TYPES_MAX = 240  # 0: acyclic synchronous, 1-240: synchronous every n-th SYNC
TT_EVENT_MANUFACTURER = 254
TT_EVENT_PROFILE = 255


def valid_transmission_type(tt: int) -> bool:
    """Types this device implements: synchronous 0-240 and event driven 254/255 (no RTR)."""
    return 0 <= tt <= SYNC_TYPES_MAX or tt in (TT_EVENT_MANUFACTURER, TT_EVENT_PROFILE)
