"""Scale-out: a session refused by a full server is placed on the next."""

from __future__ import annotations

from pathlib import Path

import grpc
import pytest
from conftest import ServerProcess

import freepush

#: Box centre when the robot at the origin, facing +x, touches its face.
CONTACT_X = 0.386 / 2 + 0.27


def first_observation() -> freepush.pb.Observation:
    return freepush.observation(0, 0.0, (0.0, 0.0, 0.0), 0.0, 0.0, (CONTACT_X, 0.0, 0.0))


def test_a_session_refused_by_a_full_server_goes_to_the_next(
    server_bin: Path, tmp_path: Path
) -> None:
    full = ServerProcess(server_bin, tmp_path / "full", extra=("--max-sessions", "1"))
    other = ServerProcess(server_bin, tmp_path / "other")
    (tmp_path / "full").mkdir()
    (tmp_path / "other").mkdir()
    try:
        full.start()
        other.start()
        with freepush.connect(full.address, timeout=10.0) as a, freepush.connect(
            other.address, timeout=10.0
        ) as b:
            config = {"mpc": {"horizon": 20}}
            # The full server's one place is taken.
            taken, _, index = freepush.place([a, b], first_observation(), config, (1.5, 0.0))
            assert index == 0
            with taken:
                # Alone, the full server refuses the next session.
                with pytest.raises(freepush.FreepushError) as refused:
                    with a.session(config, (1.5, 0.0), reconnect=False) as s:
                        s.step(first_observation())
                assert refused.value.code is grpc.StatusCode.RESOURCE_EXHAUSTED
                # Placed, it goes to the other, config and goal sent again.
                session, reply, index = freepush.place(
                    [a, b], first_observation(), config, (1.5, 0.0)
                )
                with session:
                    assert index == 1
                    assert reply.seq == 0
                    assert session.config.goal.x == 1.5
    finally:
        full.kill()
        other.kill()
