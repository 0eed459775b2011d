"""The client's exceptions.

Every failure the package raises is a :class:`FreepushError`: a status the
server answered with (its gRPC code, message and, for ``INVALID_ARGUMENT``,
the ``google.rpc.BadRequest`` field violations from the
``grpc-status-details-bin`` trailer), a connection that could not be made,
a reply that did not come in time, or input refused locally before anything
was sent (:class:`InputError`, also a :class:`ValueError`).
"""

from __future__ import annotations

from collections.abc import Iterable

import grpc

from freepush.vendor import rpc_pb2

#: The trailer in which a server sends a serialized ``google.rpc.Status``.
STATUS_DETAILS_KEY = "grpc-status-details-bin"
#: The type URL of a ``google.rpc.BadRequest`` detail.
BAD_REQUEST_TYPE_URL = "type.googleapis.com/google.rpc.BadRequest"

#: Codes that mean "the transport broke" rather than "the server answered":
#: a control session re-opens its stream after these (as the Rust client does).
TRANSPORT_CODES = frozenset(
    {grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.UNKNOWN, grpc.StatusCode.CANCELLED}
)

FieldViolation = tuple[str, str]


class FreepushError(Exception):
    """A failed call, stream or local check.

    Attributes:
        code: the gRPC status code (``grpc.StatusCode.INVALID_ARGUMENT`` for a
            refused request, ``UNAVAILABLE`` when the server cannot be reached,
            ``DEADLINE_EXCEEDED`` when a reply did not come in time).
        message: the server's status message, or the local reason.
        field_violations: ``(field, description)`` pairs naming each refused
            field by its path in the request, for example
            ``("config.mpc.horizon", "must be in [2, 200], got 1")``; empty
            when the failure is not about a field.
    """

    def __init__(
        self,
        code: grpc.StatusCode,
        message: str,
        field_violations: Iterable[FieldViolation] = (),
    ) -> None:
        self.code = code
        self.message = message
        self.field_violations: list[FieldViolation] = list(field_violations)
        super().__init__(f"{code.name}: {message}")

    @property
    def fields(self) -> list[str]:
        """The names of the refused fields."""
        return [field for field, _ in self.field_violations]

    def is_transport(self) -> bool:
        """Whether the failure looks like a broken transport (server gone,
        connection reset) rather than an answer: such failures are worth a
        reconnect."""
        if self.code in TRANSPORT_CODES:
            return True
        if self.code is grpc.StatusCode.INTERNAL:
            m = self.message.lower()
            return any(w in m for w in ("h2", "transport", "connection", "socket"))
        return False


class InputError(FreepushError, ValueError):
    """Input refused by the client before sending (an unknown configuration
    key, a value of the wrong type, a state of the wrong length). Its
    ``code`` is ``INVALID_ARGUMENT`` and its ``field_violations`` name the
    field by its dotted path, as the server would."""

    def __init__(self, field: str, description: str) -> None:
        super().__init__(
            grpc.StatusCode.INVALID_ARGUMENT,
            f"{field}: {description}",
            [(field, description)],
        )


def bad_request_violations(status_details: bytes) -> list[FieldViolation]:
    """The field violations of every ``google.rpc.BadRequest`` detail in a
    serialized ``google.rpc.Status``; empty when there are none or the bytes
    do not parse."""
    status = rpc_pb2.Status()
    try:
        status.ParseFromString(status_details)
    except Exception:  # noqa: BLE001 - a malformed trailer is just no detail
        return []
    violations: list[FieldViolation] = []
    for detail in status.details:
        if detail.type_url.rsplit("/", 1)[-1] != BAD_REQUEST_TYPE_URL.rsplit("/", 1)[-1]:
            continue
        bad = rpc_pb2.BadRequest()
        try:
            bad.ParseFromString(detail.value)
        except Exception:  # noqa: BLE001
            continue
        violations.extend((v.field, v.description) for v in bad.field_violations)
    return violations


def _metadata_value(metadata: Iterable[tuple[str, str | bytes]] | None, key: str) -> bytes | None:
    """The value of ``key`` in gRPC metadata (``(key, value)`` pairs)."""
    for k, v in metadata or ():
        if k == key:
            return v if isinstance(v, bytes) else v.encode()
    return None


def from_rpc_error(error: grpc.RpcError) -> FreepushError:
    """The :class:`FreepushError` of a failed gRPC call, with the field
    violations decoded from its ``grpc-status-details-bin`` trailer."""
    code_fn = getattr(error, "code", None)
    code = code_fn() if callable(code_fn) else None
    if not isinstance(code, grpc.StatusCode):
        code = grpc.StatusCode.UNKNOWN
    details_fn = getattr(error, "details", None)
    message = details_fn() if callable(details_fn) else None
    trailers_fn = getattr(error, "trailing_metadata", None)
    trailers = trailers_fn() if callable(trailers_fn) else None
    raw = _metadata_value(trailers, STATUS_DETAILS_KEY)
    violations = bad_request_violations(raw) if raw else []
    return FreepushError(code, message or str(error), violations)
