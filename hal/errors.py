"""Typed errors that a user can act on.

Every expected fault (bad input, a device that misbehaves, a corrupt file) raises a subclass of
`SonojointError` with a message that says what is wrong and what to do; the CLI prints that
message on one line and exits non-zero, without a traceback.
"""


class SonojointError(Exception):
    """Base class of every expected, user-actionable error."""


class InputError(SonojointError):
    """A file or argument given by the user cannot be used as it is."""


class OutputError(SonojointError):
    """A result could not be written (disk full, a file size limit, permissions)."""


class DeviceError(SonojointError):
    """A device is missing, misbehaves, or stopped answering."""


class DeviceNotFoundError(DeviceError):
    """No device matched what the configuration asked for (not plugged in, wrong IDs or port)."""


class DeviceTimeoutError(DeviceError):
    """The device is connected but nothing usable arrived within the timeout."""


class DeviceDisconnectedError(DeviceError):
    """The device went away while in use (unplugged, powered off, cable fault)."""


class ProtocolError(DeviceError):
    """Bytes arrive but do not form valid frames (wrong baud rate, wrong firmware, bad link)."""


class CommandError(DeviceError):
    """The device refused or did not acknowledge a command."""
