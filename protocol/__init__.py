"""Wire protocol of the tactile pushing system: messages, keys, images, clocks, Zenoh.

The only package that both ``finger_edge`` (Raspberry Pi) and ``workstation``
import. Decoding never executes anything and raises only :class:`DecodeError`.
"""

from protocol.codec import (
    MAX_PAYLOAD_BYTES,
    DecodeError,
    MessageError,
    decode,
    decode_as,
    encode,
)
from protocol.messages import (
    ALL_MESSAGES,
    ClockProbe,
    ClockReply,
    ControlTelemetry,
    FingerStatus,
    LedCommand,
    PushReply,
    PushRequest,
    PushSpec,
    RobotState,
    SimCameraFrame,
    StatusQuery,
    TactileFrame,
    YawCommand,
)

__version__ = "0.1.0"

__all__ = [
    "ALL_MESSAGES",
    "MAX_PAYLOAD_BYTES",
    "ClockProbe",
    "ClockReply",
    "ControlTelemetry",
    "DecodeError",
    "FingerStatus",
    "LedCommand",
    "MessageError",
    "PushReply",
    "PushRequest",
    "PushSpec",
    "RobotState",
    "SimCameraFrame",
    "StatusQuery",
    "TactileFrame",
    "YawCommand",
    "__version__",
    "decode",
    "decode_as",
    "encode",
]
