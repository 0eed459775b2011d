"""A session survives a server restart: it re-opens its stream, resends the
config with the current goal and the observation waiting for its reply."""

from __future__ import annotations

import math

import grpc
import pytest
from conftest import ServerProcess

import freepush

CONTACT_X = 0.386 / 2 + 0.27


def obs(seq: int) -> freepush.pb.Observation:
    return freepush.observation(seq, 0.1 * seq, (0.0, 0.0, 0.0), 0.0, 0.0, (CONTACT_X, 0.0, 0.0))


def test_session_reconnects_after_a_server_restart(restartable_server: ServerProcess) -> None:
    address = restartable_server.start()
    with freepush.connect(address, timeout=10.0, retries=5, backoff=0.2) as client:
        with client.session(
            {"mpc": {"horizon": 20}},
            (1.5, 0.0),
            session_name="pytest-reconnect",
            reply_timeout=60.0,
        ) as session:
            first = session.step(obs(0))
            assert first.seq == 0
            assert first.goal_distance == pytest.approx(1.5 - CONTACT_X)
            # The goal changed on the old stream must reach the new one.
            session.set_goal((1.0, 0.5))

            restartable_server.kill()
            assert restartable_server.start() == address

            second = session.step(obs(1))
            assert second.seq == 1
            assert session.reconnects == 1
            assert second.goal_distance == pytest.approx(math.hypot(1.0 - CONTACT_X, 0.5))
            # The new server saw the session config again.
            stats = client.stats()
            assert stats.total_sessions == 1
            assert [s.name for s in stats.sessions] == ["pytest-reconnect"]
            assert stats.sessions[0].solves == 1

            third = session.step(obs(2))
            assert third.seq == 2 and session.reconnects == 1


def test_without_reconnect_a_broken_stream_is_an_error(restartable_server: ServerProcess) -> None:
    address = restartable_server.start()
    with freepush.connect(address, timeout=10.0) as client:
        with client.session(None, (1.5, 0.0), reconnect=False, reply_timeout=60.0) as session:
            session.step(obs(0))
            restartable_server.kill()
            with pytest.raises(freepush.FreepushError) as e:
                session.step(obs(1))
            assert e.value.code is grpc.StatusCode.UNAVAILABLE
            assert session.reconnects == 0


def test_reconnect_gives_up_when_the_server_stays_away(restartable_server: ServerProcess) -> None:
    address = restartable_server.start()
    with freepush.connect(address, timeout=0.5, retries=2, backoff=0.05) as client:
        with client.session(None, (1.5, 0.0), reply_timeout=30.0) as session:
            session.step(obs(0))
            restartable_server.kill()
            with pytest.raises(freepush.FreepushError) as e:
                session.step(obs(1))
            assert e.value.code is grpc.StatusCode.UNAVAILABLE
            assert "could not be re-opened after 2 attempt" in str(e.value)
