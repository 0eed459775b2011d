"""Connecting to a ``freepush-server``: :func:`connect` and :class:`Client`,
the handle for the one-shot calls (:meth:`Client.plan`,
:meth:`Client.simulate`, :meth:`Client.stats`, :meth:`Client.health`) and
for opening control :class:`~freepush.session.Session` streams.

A client owns one gRPC channel (one HTTP/2 connection that every call and
stream shares, re-dialled by gRPC after it drops). It is safe to use from
several threads; a session is not (see :class:`~freepush.session.Session`).

A secured server takes TLS (``ca``, and ``cert`` with ``key`` for mutual
TLS) and a bearer token (``token``): :func:`connect` puts them on the
channel, so every call, stream and reconnect carries them.
"""

from __future__ import annotations

import collections
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any, TypeVar

import grpc

from freepush.convert import (
    ConfigLike,
    ControlLike,
    GoalLike,
    PathLike,
    StateLike,
    session_config,
    to_config,
    to_controls,
    to_goal,
    to_state,
)
from freepush.errors import FreepushError, from_rpc_error
from freepush.session import Session
from freepush.v1 import freepush_pb2 as pb
from freepush.v1 import freepush_pb2_grpc as pb_grpc
from freepush.vendor import health_pb2

#: The full method name of the standard health check.
HEALTH_CHECK_METHOD = "/grpc.health.v1.Health/Check"

R = TypeVar("R")



@dataclass(frozen=True)
class ConnectOptions:
    """How to reach the server.

    Attributes:
        timeout: how long :func:`connect` waits for the connection, s, and
            how long a session waits for it again on each reconnect attempt.
        retries: reconnect attempts of a session whose stream broke, before
            the step fails.
        backoff: wait before a session's first reconnect attempt, s; doubled
            before each next one, capped at 5 s.
        max_message_bytes: largest reply decoded (replies with plans are the
            large ones).
    """

    timeout: float = 5.0
    retries: int = 3
    backoff: float = 0.2
    max_message_bytes: int = 64 << 20

    def backoff_for(self, attempt: int) -> float:
        """The wait before reconnect attempt ``attempt`` (1-based), s."""
        return min(self.backoff * 2 ** max(attempt - 1, 0), 5.0)


def normalize_address(address: str) -> str:
    """The gRPC target of ``address``: ``http://host:port``,
    ``https://host:port`` and ``host:port`` all give ``host:port`` (see
    :func:`wants_tls` for the scheme)."""
    address = address.strip()
    for scheme in ("http://", "https://"):
        if address.startswith(scheme):
            address = address[len(scheme) :]
    address = address.rstrip("/")
    if not address:
        raise FreepushError(grpc.StatusCode.INVALID_ARGUMENT, "empty server address")
    return address


def wants_tls(address: str, tls_options: bool) -> bool:
    """Whether to talk TLS to ``address``: an ``https://`` one, or one
    without a scheme when TLS options are given. TLS options with an
    ``http://`` address are refused."""
    address = address.strip()
    if address.startswith("https://"):
        return True
    if address.startswith("http://"):
        if tls_options:
            raise FreepushError(
                grpc.StatusCode.INVALID_ARGUMENT,
                f"TLS options were given for the plain-text address {address!r}: use https://",
            )
        return False
    return tls_options


def _pem(source: str | os.PathLike[str] | bytes | None, what: str) -> bytes | None:
    if source is None or isinstance(source, bytes):
        return source
    try:
        with open(source, "rb") as f:
            return f.read()
    except OSError as e:
        raise FreepushError(
            grpc.StatusCode.INVALID_ARGUMENT, f"reading the {what} {source}: {e}"
        ) from None


class _CallDetails(
    collections.namedtuple(
        "_CallDetails",
        ("method", "timeout", "metadata", "credentials", "wait_for_ready", "compression"),
    ),
    grpc.ClientCallDetails,
):
    pass


class _Bearer(
    grpc.UnaryUnaryClientInterceptor,
    grpc.UnaryStreamClientInterceptor,
    grpc.StreamUnaryClientInterceptor,
    grpc.StreamStreamClientInterceptor,
):
    """Adds ``authorization: Bearer <token>`` to every call."""

    def __init__(self, token: str) -> None:
        token = token.strip()
        if not token or not all(33 <= ord(c) <= 126 for c in token):
            raise FreepushError(
                grpc.StatusCode.INVALID_ARGUMENT,
                "a token is non-empty printable ASCII without spaces",
            )
        self._header = ("authorization", f"Bearer {token}")

    def __repr__(self) -> str:
        return "_Bearer(..)"

    def _details(self, d: grpc.ClientCallDetails) -> _CallDetails:
        metadata = [*(d.metadata or ()), self._header]
        return _CallDetails(
            d.method,
            d.timeout,
            metadata,
            d.credentials,
            getattr(d, "wait_for_ready", None),
            getattr(d, "compression", None),
        )

    def intercept_unary_unary(self, continuation: Any, details: Any, request: Any) -> Any:
        return continuation(self._details(details), request)

    def intercept_unary_stream(self, continuation: Any, details: Any, request: Any) -> Any:
        return continuation(self._details(details), request)

    def intercept_stream_unary(self, continuation: Any, details: Any, requests: Any) -> Any:
        return continuation(self._details(details), requests)

    def intercept_stream_stream(self, continuation: Any, details: Any, requests: Any) -> Any:
        return continuation(self._details(details), requests)


def connect(
    address: str,
    timeout: float = 5.0,
    *,
    retries: int = 3,
    backoff: float = 0.2,
    max_message_bytes: int = 64 << 20,
    ca: str | os.PathLike[str] | bytes | None = None,
    cert: str | os.PathLike[str] | bytes | None = None,
    key: str | os.PathLike[str] | bytes | None = None,
    server_name: str | None = None,
    token: str | None = None,
) -> Client:
    """Connects to a ``freepush-server`` at ``address`` (``host:port``,
    ``http://host:port`` or ``https://host:port``) and waits up to
    ``timeout`` seconds for the connection to be ready.

    ``retries`` and ``backoff`` govern how a control session re-opens its
    stream after the connection broke (see :class:`ConnectOptions`).

    TLS (an ``https://`` address, or any of ``ca``, ``cert``,
    ``server_name`` given): ``ca`` is the CA that signed the server's
    certificate (the system's roots when ``None``); ``cert`` and ``key``
    are this client's certificate and key for a server that asks for one
    (mutual TLS); each is a PEM file's path or its contents as bytes.
    ``server_name`` is the name the server's certificate must carry when
    it is not the address's host. ``token`` is sent as
    ``authorization: Bearer <token>`` with every call.

    Raises:
        FreepushError: with code ``UNAVAILABLE`` when no connection could be
            made in time (a refused TLS handshake included), and
            ``INVALID_ARGUMENT`` for unreadable files or a bad token.
    """
    options = ConnectOptions(
        timeout=timeout, retries=retries, backoff=backoff, max_message_bytes=max_message_bytes
    )
    target = normalize_address(address)
    if (cert is None) != (key is None):
        raise FreepushError(
            grpc.StatusCode.INVALID_ARGUMENT,
            "a client certificate needs its key, and a key its certificate",
        )
    tls = wants_tls(address, ca is not None or cert is not None or server_name is not None)
    bearer = _Bearer(token) if token is not None else None
    channel_options: list[tuple[str, Any]] = [
        ("grpc.max_receive_message_length", max_message_bytes),
        ("grpc.max_send_message_length", -1),
        # Re-dial quickly after the server restarts (gRPC's default
        # starts at 1 s and grows to 120 s).
        ("grpc.initial_reconnect_backoff_ms", 100),
        ("grpc.min_reconnect_backoff_ms", 100),
        ("grpc.max_reconnect_backoff_ms", 1000),
        ("grpc.keepalive_time_ms", 20_000),
        ("grpc.keepalive_permit_without_calls", 0),
        ("grpc.enable_retries", 0),
    ]
    if server_name is not None:
        channel_options.append(("grpc.ssl_target_name_override", server_name))
    if tls:
        credentials = grpc.ssl_channel_credentials(
            root_certificates=_pem(ca, "CA certificate"),
            private_key=_pem(key, "client key"),
            certificate_chain=_pem(cert, "client certificate"),
        )
        channel = grpc.secure_channel(target, credentials, options=channel_options)
    else:
        channel = grpc.insecure_channel(target, options=channel_options)
    try:
        grpc.channel_ready_future(channel).result(timeout=timeout)
    except grpc.FutureTimeoutError:
        channel.close()
        raise FreepushError(
            grpc.StatusCode.UNAVAILABLE,
            f"cannot connect to {target}: not ready within {timeout:g} s",
        ) from None
    return Client(channel, target, options, bearer)


class Client:
    """A connection to a freepush server. Use :func:`connect` to make one;
    close it with :meth:`close` or a ``with`` block.

    Every call takes an optional ``timeout`` (s) after which it fails with
    ``DEADLINE_EXCEEDED``; without one it waits as long as the server takes.
    Failures raise :class:`~freepush.errors.FreepushError`.
    """

    def __init__(
        self,
        channel: grpc.Channel,
        address: str,
        options: ConnectOptions,
        bearer: _Bearer | None = None,
    ) -> None:
        self._channel = channel
        self._address = address
        self._options = options
        self._closed = False
        # The token goes with every FreePush call; health needs none.
        calls = channel if bearer is None else grpc.intercept_channel(channel, bearer)
        self._stub = pb_grpc.FreePushStub(calls)
        self._health_check = channel.unary_unary(
            HEALTH_CHECK_METHOD,
            request_serializer=health_pb2.HealthCheckRequest.SerializeToString,
            response_deserializer=health_pb2.HealthCheckResponse.FromString,
        )

    @property
    def address(self) -> str:
        """The server's address (``host:port``)."""
        return self._address

    @property
    def options(self) -> ConnectOptions:
        return self._options

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` was called."""
        return self._closed

    @property
    def channel(self) -> grpc.Channel:
        """The gRPC channel, for other services on the same server (without
        the token: enough for health)."""
        return self._channel

    @property
    def stub(self) -> pb_grpc.FreePushStub:
        """The generated stub, for calls the wrappers don't cover."""
        return self._stub

    def _call(self, method: Callable[..., R], request: Any, timeout: float | None) -> R:
        if self._closed:
            raise FreepushError(grpc.StatusCode.CANCELLED, "the client was closed")
        try:
            return method(request, timeout=timeout)
        except grpc.RpcError as e:
            raise from_rpc_error(e) from None

    def plan(
        self,
        config: ConfigLike,
        state: StateLike,
        goal: GoalLike,
        *,
        timeout: float | None = None,
    ) -> pb.PlanReply:
        """One cold-started solve from ``state`` (9 values
        ``[x_r, y_r, theta_r, v_r, omega_r, phi, d, phi_dot, d_dot]``) to the
        object goal ``goal`` with ``config`` (dict, ``Config`` or ``None``
        for the server's defaults)."""
        request = pb.PlanRequest(
            config=to_config(config), state=to_state(state), goal=to_goal(goal)
        )
        return self._call(self._stub.Plan, request, timeout)

    def simulate(
        self,
        config: ConfigLike,
        x0: StateLike,
        controls: Sequence[ControlLike],
        dt: float,
        *,
        timeout: float | None = None,
    ) -> pb.SimulateReply:
        """The model rolled forward from ``x0`` under ``controls`` (each
        ``(a, xi)`` held for ``dt`` seconds); the reply has the state after
        each control."""
        request = pb.SimulateRequest(
            config=to_config(config),
            x0=to_state(x0, "x0"),
            controls=to_controls(controls),
            dt=dt,
        )
        return self._call(self._stub.Simulate, request, timeout)

    def stats(self, *, timeout: float | None = None) -> pb.StatsReply:
        """Server-wide and per-session statistics."""
        return self._call(self._stub.GetStats, pb.StatsRequest(), timeout)

    def health(self, service: str = "", *, timeout: float | None = None) -> str:
        """The standard health check of ``service`` (``""``: the whole
        server), as the status name: ``"SERVING"``, ``"NOT_SERVING"``, ..."""
        reply = self._call(
            self._health_check, health_pb2.HealthCheckRequest(service=service), timeout
        )
        try:
            return health_pb2.HealthCheckResponse.ServingStatus.Name(reply.status)
        except ValueError:  # a status newer than this client
            return f"UNKNOWN({reply.status})"

    def wait_healthy(self, timeout: float = 10.0, service: str = "") -> None:
        """Waits until :meth:`health` says ``SERVING``."""
        deadline = time.monotonic() + timeout
        last = "no answer"
        while True:
            try:
                last = self.health(service, timeout=max(0.1, deadline - time.monotonic()))
                if last == "SERVING":
                    return
            except FreepushError as e:
                last = str(e)
            if time.monotonic() >= deadline:
                raise FreepushError(
                    grpc.StatusCode.UNAVAILABLE,
                    f"{self._address} not serving within {timeout:g} s: {last}",
                )
            time.sleep(0.05)

    def session(
        self,
        config: ConfigLike | pb.SessionConfig = None,
        goal: GoalLike | None = None,
        *,
        path: PathLike | None = None,
        reconnect: bool = True,
        reply_timeout: float | None = None,
        **session_opts: Any,
    ) -> Session:
        """Opens a control stream pushing the object to ``goal``, or along
        ``path`` (a list of ``(x, y)`` waypoints, a dict or a ``Path``).

        ``config`` is a ``Config`` (message or dict, ``None`` for the server's
        defaults) or a whole ``SessionConfig``; ``session_opts`` are the other
        ``SessionConfig`` fields (``goal_tolerance``, ``contact_tolerance``,
        ``include_plan``, ``session_name``). ``reconnect`` re-opens a broken
        stream (resending the config with the current goal);
        ``reply_timeout`` bounds each :meth:`Session.step`, s.

        Use it as a context manager so the stream is closed::

            with client.session({"mpc": {"horizon": 20}}, goal=(1.5, 0.0)) as s:
                reply = s.step(observation)
        """
        message = session_config(config, goal, path=path, **session_opts)
        return Session(self, message, reconnect=reconnect, reply_timeout=reply_timeout)

    def close(self) -> None:
        """Closes the channel (open sessions end with it)."""
        self._closed = True
        self._channel.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Client({self._address!r})"
