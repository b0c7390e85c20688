"""The client's exceptions, under one root, split by whose fault it was::

    ClientError
    ├── ServerError        the server answered with an error message (code, message, request, fatal)
    ├── ProtocolMismatch   the peer is not a protocol-1 avatar server (no hello first, another version)
    └── Disconnected       the connection closed (close code and reason)

Messages the server sends that do not decode are not raised: they are counted in
``ClientStats.decode_errors`` and dropped (the wire decoder keeps its state).
"""

from __future__ import annotations

from avatar_server.wire import ErrorCode


class ClientError(Exception):
    """Root of the errors avatar_client raises."""


class ServerError(ClientError):
    """The server's error message (SPEC 8).

    code: an :class:`~avatar_server.wire.ErrorCode`, or a plain int for a code this
    client does not know; request: the type of the client message it answers (16
    subscribe, 17 set_rate, 18 context, 19 calibrate) or None; fatal: the server closes
    the connection after it.
    """

    def __init__(self, code: int, message: str, request: int | None = None, fatal: bool = False) -> None:
        try:
            code = ErrorCode(code)
        except ValueError:
            code = int(code)
        self.code, self.message, self.request, self.fatal = code, message, request, fatal
        super().__init__(f"server error {int(code)} ({self.code_name}){' [fatal]' if fatal else ''}: {message}")

    @property
    def code_name(self) -> str:
        return self.code.name.lower() if isinstance(self.code, ErrorCode) else "unknown"


class ProtocolMismatch(ClientError):
    """The server did not start with a protocol-1 hello; the client closed the connection."""


class Disconnected(ClientError):
    """The connection is closed; code and reason are the websocket close frame's (None if none)."""

    def __init__(self, code: int | None, reason: str = "") -> None:
        self.code, self.reason = code, reason
        super().__init__(f"connection closed (code {code}{': ' + reason if reason else ''})")
