"""The exception tree of teleop.

::

    TeleopError
    ├── ConfigError                 settings file missing, unreadable or invalid (exit 2)
    ├── CalibrationError            a fit or a calibration file that cannot be used
    │   └── CalibrationFileError    corrupt file, or one made for another arm
    ├── FrameError                  a tracking message that is not a usable frame (dropped)
    ├── TrackingError               the tracking service link
    ├── ArmError                    anything an arm backend reports, with ``arm`` set
    │   ├── ArmConnectionError      host unreachable, link lost, telemetry stale
    │   ├── RemoteControlError      the controller is not in remote control
    │   ├── RegistersInUseError     RTDE input registers owned by another program
    │   ├── ProtectiveStopError     the controller is in a protective or emergency stop
    │   └── ArmCommandError         a command the controller refused (ur_rtde returned False)
    ├── GripperError                gripper socket or protocol failure
    └── RecordingError              a session file that cannot be read or written
"""

from __future__ import annotations


class TeleopError(Exception):
    """Base class of every error teleop raises on purpose."""


class ConfigError(TeleopError):
    """The settings cannot be used. ``key`` is the dotted path, when one is to blame."""

    def __init__(self, message: str, *, key: str | None = None) -> None:
        super().__init__(message)
        self.key = key


class CalibrationError(TeleopError):
    """A calibration fit that is impossible or implausible; the message says why."""


class CalibrationFileError(CalibrationError):
    """A persisted calibration that is corrupt or belongs to another arm."""


class FrameError(TeleopError):
    """A tracking message that cannot become a frame; ``reason`` is a short machine tag."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


class TrackingError(TeleopError):
    """The tracking service could not be reached or spoke an unknown protocol."""


class ArmError(TeleopError):
    """An arm backend failure; ``arm`` names the arm ("left"/"right")."""

    def __init__(self, arm: str, message: str) -> None:
        super().__init__(f"arm {arm}: {message}")
        self.arm = arm
        self.message = message


class ArmConnectionError(ArmError):
    """The controller cannot be reached, the link dropped, or its telemetry went stale."""


class RemoteControlError(ArmError):
    """The controller refuses external control: enable remote control on the teach pendant."""


class RegistersInUseError(ArmError):
    """Another program (or a second teleop) owns the RTDE input registers."""


class ProtectiveStopError(ArmError):
    """The controller is in a protective or emergency stop; commands are refused."""


class ArmCommandError(ArmError):
    """The controller refused or failed a command (ur_rtde returned False)."""


class GripperError(TeleopError):
    """The gripper could not be reached or answered outside its protocol."""


class RecordingError(TeleopError):
    """A session recording that cannot be written, opened or analysed."""
