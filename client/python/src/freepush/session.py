"""A control session: one ``Control`` stream per robot.

The stream's first message is the :class:`SessionConfig`; after it the
client sends one observation per control period and the server answers each
with one ``ControlReply`` carrying the next velocity command.

**Newest wins.** The server keeps a single pending slot per stream: an
observation that arrives while the solver is still busy with an earlier one
*replaces* any observation still waiting there, and the replaced one is
never answered (it is counted in ``ControlReply.dropped_observations``).
:meth:`Session.step` sends one observation and blocks until *its* reply
(matched by ``seq``) arrives, so nothing is ever waiting behind it and every
step gets its reply. A caller that needs a reply within a control period
gives the session a ``reply_timeout`` and acts on the timeout (for example
stops the robot): the late reply is skipped by the next step.

**Reconnects.** When the stream breaks with a transport failure
(``UNAVAILABLE``, ``UNKNOWN``, ``CANCELLED``: the server restarted, the
connection reset), the session waits for the connection again with the
client's backoff, opens a new stream, sends the session config again (with
the latest goal) and re-sends the observation that was waiting for its
reply; ``step`` then returns the reply from the new stream. Each stream owns
its warm start, so the first solve after a reconnect is cold (slower), and
the server's per-session statistics start again. Answers such as
``INVALID_ARGUMENT`` (a bad config or observation) are never retried.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Iterator
from types import TracebackType
from typing import TYPE_CHECKING, Union

import grpc

from freepush.convert import GoalLike, ObservationLike, PathLike, to_goal, to_observation, to_path
from freepush.errors import FreepushError, from_rpc_error
from freepush.v1 import freepush_pb2 as pb

if TYPE_CHECKING:
    from freepush.client import Client


class _End:
    """The server ended the stream cleanly."""


_END = _End()
_Event = Union[pb.ControlReply, FreepushError, _End]


class _Stream:
    """One ``Control`` call: a queue feeding its request iterator, and a
    reader thread moving every reply (then the stream's end or its error)
    into ``inbound``."""

    def __init__(self, stub: object, first: pb.ControlRequest) -> None:
        self._outbound: queue.SimpleQueue[pb.ControlRequest | None] = queue.SimpleQueue()
        self.inbound: queue.SimpleQueue[_Event] = queue.SimpleQueue()
        self._outbound.put(first)
        self._call = stub.Control(self._requests())  # type: ignore[attr-defined]
        self._reader = threading.Thread(
            target=self._read, name="freepush-session-reader", daemon=True
        )
        self._reader.start()

    def _requests(self) -> Iterator[pb.ControlRequest]:
        while True:
            request = self._outbound.get()
            if request is None:
                return
            yield request

    def _read(self) -> None:
        try:
            for reply in self._call:
                self.inbound.put(reply)
            self.inbound.put(_END)
        except grpc.RpcError as e:
            self.inbound.put(from_rpc_error(e))
        finally:
            # Releases gRPC's thread waiting in `_requests` on a call that is over.
            self._outbound.put(None)

    def send(self, request: pb.ControlRequest) -> None:
        self._outbound.put(request)

    def half_close(self) -> None:
        """No more requests: the server answers what it has and ends the stream."""
        self._outbound.put(None)

    def wait_ended(self, timeout: float) -> bool:
        self._reader.join(timeout)
        return not self._reader.is_alive()

    def cancel(self) -> None:
        self._call.cancel()
        self._outbound.put(None)


class Session:
    """An open control stream plus what is needed to open it again.

    Made by :meth:`freepush.Client.session`; use it as a context manager, or
    call :meth:`close`. A session is meant for one thread: call ``step`` and
    ``set_goal`` from the same thread (or guard them with a lock).

    A bad config is refused by the server on the stream, so it shows up as
    the :class:`~freepush.errors.FreepushError` of the first :meth:`step`.
    """

    def __init__(
        self,
        client: Client,
        config: pb.SessionConfig,
        *,
        reconnect: bool = True,
        reply_timeout: float | None = None,
    ) -> None:
        self._client = client
        self._config = config
        self._reconnect = reconnect
        self.reply_timeout = reply_timeout
        self._pending: pb.Observation | None = None
        self._reconnects = 0
        self._closed = False
        self._last_reply: pb.ControlReply | None = None
        self._stream = self._open()

    def _open(self) -> _Stream:
        return _Stream(self._client.stub, pb.ControlRequest(config=self._config))

    @property
    def config(self) -> pb.SessionConfig:
        """A copy of the session config as it would be sent now (with the latest goal)."""
        copy = pb.SessionConfig()
        copy.CopyFrom(self._config)
        return copy

    @property
    def goal(self) -> pb.Goal:
        """The current goal."""
        goal = pb.Goal()
        goal.CopyFrom(self._config.goal)
        return goal

    @property
    def reconnects(self) -> int:
        """How often the stream was re-opened after breaking."""
        return self._reconnects

    @property
    def last_reply(self) -> pb.ControlReply | None:
        """The reply the last successful :meth:`step` returned."""
        return self._last_reply

    @property
    def closed(self) -> bool:
        return self._closed

    def step(self, observation: ObservationLike, timeout: float | None = None) -> pb.ControlReply:
        """Sends one observation and blocks until its reply arrives.

        The reply is the one whose ``seq`` is the observation's (older
        replies still in flight, after an earlier timeout, are skipped).
        Because the server answers the newest observation it has and drops
        older waiting ones, a blocking step, which never leaves an
        observation waiting, always gets its reply. After a transport
        failure the session reconnects and re-sends this observation (see
        the module docs).

        Number the observations of a session increasingly (``seq`` and
        ``client_time``): replies are matched by ``seq``, and the server
        derives rates from consecutive observations only while
        ``client_time`` increases.

        Args:
            observation: a ``freepush.pb.Observation``, a dict of its
                fields, or the result of :func:`freepush.observation`.
            timeout: the longest wait for the reply, s (reconnects
                included); defaults to the session's ``reply_timeout``;
                ``None`` waits as long as it takes.

        Raises:
            FreepushError: the server's status (``INVALID_ARGUMENT`` for a
                bad config or observation, with the field named), or
                ``DEADLINE_EXCEEDED`` when no reply came within the timeout,
                or ``UNAVAILABLE`` when the stream broke and could not be
                re-opened (or the server ended it).
        """
        if self._closed:
            raise FreepushError(grpc.StatusCode.FAILED_PRECONDITION, "the session is closed")
        if self._client.closed:
            raise FreepushError(grpc.StatusCode.CANCELLED, "the client was closed")
        obs = to_observation(observation)
        limit = self.reply_timeout if timeout is None else timeout
        deadline = None if limit is None else time.monotonic() + limit
        self._pending = obs
        self._stream.send(pb.ControlRequest(observation=obs))
        attempts = 0
        while True:
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                event = self._stream.inbound.get(timeout=remaining)
            except queue.Empty:
                raise FreepushError(
                    grpc.StatusCode.DEADLINE_EXCEEDED,
                    f"no reply to observation {obs.seq} within {limit:g} s",
                ) from None
            if isinstance(event, pb.ControlReply):
                if event.seq >= obs.seq:
                    self._pending = None
                    self._last_reply = event
                    return event
                continue
            if isinstance(event, _End):
                raise FreepushError(
                    grpc.StatusCode.UNAVAILABLE,
                    "the control stream was ended by the server without a reply "
                    f"to observation {obs.seq}",
                )
            if self._client.closed:
                raise FreepushError(grpc.StatusCode.CANCELLED, "the client was closed") from event
            if not (self._reconnect and event.is_transport()):
                raise event
            attempts += 1
            retries = max(self._client.options.retries, 1)
            if attempts > retries:
                raise FreepushError(
                    grpc.StatusCode.UNAVAILABLE,
                    f"the control stream broke and could not be re-opened after {retries} "
                    f"attempt(s): {event}",
                ) from event
            self._reopen(attempts, deadline)

    def _reopen(self, attempt: int, deadline: float | None) -> None:
        """Re-opens the stream (attempt number ``attempt``): waits the
        backoff and for the connection, sends the config again and the
        observation still waiting for its reply."""
        options = self._client.options
        wait = options.backoff_for(attempt)
        if deadline is not None:
            wait = min(wait, max(0.0, deadline - time.monotonic()))
        time.sleep(wait)
        ready_timeout = options.timeout
        if deadline is not None:
            ready_timeout = min(ready_timeout, max(0.0, deadline - time.monotonic()))
        try:
            grpc.channel_ready_future(self._client.channel).result(timeout=ready_timeout)
        except grpc.FutureTimeoutError:
            pass  # the new stream fails at once and counts as the next attempt
        self._stream.cancel()
        self._stream = self._open()
        if self._pending is not None:
            self._stream.send(pb.ControlRequest(observation=self._pending))
        self._reconnects += 1

    def set_goal(self, goal: GoalLike) -> None:
        """Changes the object goal of the running session (kept for
        reconnects). Takes effect from the next observation the server
        answers."""
        if self._closed:
            raise FreepushError(grpc.StatusCode.FAILED_PRECONDITION, "the session is closed")
        message = to_goal(goal)
        self._config.ClearField("path")
        self._config.goal.CopyFrom(message)
        self._stream.send(pb.ControlRequest(goal=message))

    def set_path(self, path: PathLike) -> None:
        """Makes the running session follow ``path`` (see
        :func:`freepush.convert.to_path`; kept for reconnects). Replies then
        report ``path_progress``, ``path_remaining`` and ``lateral_error``."""
        if self._closed:
            raise FreepushError(grpc.StatusCode.FAILED_PRECONDITION, "the session is closed")
        message = to_path(path)
        self._config.ClearField("goal")
        self._config.path.CopyFrom(message)
        self._stream.send(pb.ControlRequest(path=message))

    def close(self, timeout: float = 2.0) -> None:
        """Ends the stream: half-closes it, waits up to ``timeout`` seconds
        for the server to end it, then cancels it. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stream.half_close()
        self._stream.wait_ended(timeout)
        self._stream.cancel()

    def __enter__(self) -> Session:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __repr__(self) -> str:
        name = self._config.session_name or "unnamed"
        return f"Session({self._client.address!r}, name={name!r}, reconnects={self._reconnects})"


def place(
    clients: list[Client],
    observation: ObservationLike,
    config: object = None,
    goal: GoalLike | None = None,
    *,
    first: int = 0,
    **session_opts: object,
) -> tuple[Session, pb.ControlReply, int]:
    """Opens a session on the first of several servers that takes it.

    Starting at ``clients[first]`` (and wrapping around), opens a session
    with ``config`` and ``goal`` (as :meth:`freepush.Client.session`) and
    sends ``observation`` as its first step; a server that refuses it with
    ``RESOURCE_EXHAUSTED`` (it is full: admission control or
    ``--max-sessions``) or cannot be reached is skipped, and the next one is
    sent the configuration, the goal and the observation again. Any other
    refusal (a bad configuration) is raised at once: every server would
    give it.

    Returns:
        The open session (it reconnects to its server after a transport
        failure from then on), the reply to ``observation``, and the index
        of the client that took the session.

    Raises:
        FreepushError: the last server's refusal when none took it.
    """
    if not clients:
        raise FreepushError(grpc.StatusCode.INVALID_ARGUMENT, "no server to place the session on")
    last: FreepushError | None = None
    for k in range(len(clients)):
        index = (first + k) % len(clients)
        session = clients[index].session(config, goal, reconnect=False, **session_opts)  # type: ignore[arg-type]
        try:
            reply = session.step(observation)
        except FreepushError as e:
            session.close()
            if e.code is grpc.StatusCode.RESOURCE_EXHAUSTED or e.is_transport():
                last = e
                continue
            raise
        session._reconnect = True
        return session, reply, index
    assert last is not None
    raise last

