"""The exception tree. Every error this package raises on purpose derives from
:class:`AvatarError`, so a caller (the CLI, the daemon) can catch one root.

AvatarError
├── InputError            bad data from outside: a file, a device, a client
│   ├── BvhError          a malformed or unsupported BVH file
│   ├── RetargetError     a BVH whose joints we cannot map to our skeleton
│   ├── RecordingError    a damaged, truncated or unknown-version recording
│   ├── CsvImportError    a sensor CSV with bad columns or values
│   ├── ProtocolError     a malformed or unacceptable wire message (has an error ``code``)
│   └── DeviceError       a tracker answered its startup commands wrongly or not at all
└── UsageError            our own misuse: wrong arguments, unknown solver name
"""


class AvatarError(Exception):
    """Root of all errors raised by avatar_server."""


class InputError(AvatarError, ValueError):
    """Data from outside the program is malformed; the message says where and how."""


class BvhError(InputError):
    """A BVH file could not be parsed."""


class RetargetError(InputError):
    """A BVH skeleton's joints could not be mapped onto the H-Anim skeleton."""


class RecordingError(InputError):
    """A recording file is damaged, truncated or of an unknown version."""


class CsvImportError(InputError):
    """A sensor CSV file has missing columns or bad values."""


class ProtocolError(InputError):
    """A wire message (from a client or the server) is malformed or not allowed.

    ``code`` is the protocol error code (``avatar_server.wire.ErrorCode``, an int
    listed in ``protocol/SPEC.md``) that the server sends back in its error message.
    """

    def __init__(self, code: int, message: str) -> None:
        super().__init__(message)
        self.code = int(code)


class DeviceError(InputError):
    """A tracker did not answer its startup sequence as its protocol says (parsers never raise this:
    garbage in a data stream is dropped and counted)."""


class UsageError(AvatarError, ValueError):
    """The program was asked to do something it cannot (bad argument or option)."""
