"""The client against a real freepush-server (see conftest.py)."""

from __future__ import annotations

import math
import queue
import time

import grpc
import pytest
from conftest import ServerProcess, free_port, wait_until

import freepush
from freepush import pb

#: Box centre when the robot at the origin, facing +x, touches its face.
CONTACT_X = 0.386 / 2 + 0.27
AT_REST_IN_CONTACT = [0.0] * 9


def start_observation(seq: int, time_s: float = 0.0, v: float = 0.0) -> pb.Observation:
    return freepush.observation(seq, time_s, (0.0, 0.0, 0.0), v, 0.0, (CONTACT_X, 0.0, 0.0))


def test_health_says_serving(client: freepush.Client) -> None:
    assert client.health() == "SERVING"
    client.wait_healthy(timeout=5.0)


def test_plan_pushes_towards_the_goal(client: freepush.Client) -> None:
    reply = client.plan({"mpc": {"horizon": 20}}, AT_REST_IN_CONTACT, (CONTACT_X + 1.2, 0.0))
    # A plan is a cold start, which stops at mpc.cold_iterations once usable.
    assert freepush.enum_name(reply, "status") in ("converged", "acceptable", "truncated")
    assert reply.v > 0.0
    assert reply.iterations > 0 and reply.solve_time_us > 0
    assert math.isfinite(reply.cost)
    assert len(reply.plan.controls) == 20
    # The plan moves the box towards the goal.
    first, last = reply.plan.object[0], reply.plan.object[-1]
    assert last.x > first.x


def test_simulate_rolls_the_model_forward(client: freepush.Client) -> None:
    reply = client.simulate(None, AT_REST_IN_CONTACT, [(0.5, 0.0)] * 3, 0.1)
    assert len(reply.states) == 3
    v = [s.values[3] for s in reply.states]
    assert v == pytest.approx([0.05, 0.10, 0.15], abs=1e-9)
    x = [s.values[0] for s in reply.states]
    assert x == pytest.approx([0.5 * 0.5 * (0.1 * k) ** 2 for k in (1, 2, 3)], abs=1e-9)


def test_bad_horizon_names_the_field(client: freepush.Client) -> None:
    with pytest.raises(freepush.FreepushError) as e:
        client.plan({"mpc": {"horizon": 1}}, AT_REST_IN_CONTACT, (1.5, 0.0))
    err = e.value
    assert err.code is grpc.StatusCode.INVALID_ARGUMENT
    assert err.fields == ["config.mpc.horizon"]
    field, description = err.field_violations[0]
    assert "got 1" in description
    assert "config.mpc.horizon" in str(err)


def test_bad_simulate_dt_names_the_field(client: freepush.Client) -> None:
    with pytest.raises(freepush.FreepushError) as e:
        client.simulate(None, AT_REST_IN_CONTACT, [(0.0, 0.0)], 0.0)
    assert e.value.code is grpc.StatusCode.INVALID_ARGUMENT
    assert e.value.fields == ["dt"]


def test_bad_session_config_fails_the_first_step(client: freepush.Client) -> None:
    with client.session({"mpc": {"horizon": 1}}, (1.5, 0.0), reply_timeout=10.0) as s:
        with pytest.raises(freepush.FreepushError) as e:
            s.step(start_observation(0))
        assert s.reconnects == 0
    assert e.value.code is grpc.StatusCode.INVALID_ARGUMENT
    assert e.value.fields == ["config.mpc.horizon"]


def test_bad_observation_names_the_field(client: freepush.Client) -> None:
    obs = start_observation(0)
    obs.v = float("nan")
    with client.session(None, (1.5, 0.0), reply_timeout=10.0) as s:
        with pytest.raises(freepush.FreepushError) as e:
            s.step(obs)
    assert e.value.code is grpc.StatusCode.INVALID_ARGUMENT
    assert e.value.fields == ["observation.v"]


def test_unknown_config_key_is_refused_before_sending(client: freepush.Client) -> None:
    before = client.stats().total_sessions
    with pytest.raises(freepush.InputError) as e:
        client.session({"mpc": {"horizn": 20}}, (1.5, 0.0))
    assert e.value.fields == ["config.mpc.horizn"]
    with pytest.raises(freepush.InputError) as e:
        client.session(None, (1.5, 0.0), goal_tolerence=0.1)
    assert e.value.fields == ["goal_tolerence"]
    with pytest.raises(freepush.InputError) as e:
        client.plan({"robot": {"raduis": 0.3}}, AT_REST_IN_CONTACT, (1.5, 0.0))
    assert e.value.fields == ["config.robot.raduis"]
    assert client.stats().total_sessions == before


def push(
    client: freepush.Client,
    config: dict,
    goal: tuple[float, float],
    *,
    with_twist: bool = True,
    time_limit: float = 40.0,
    tolerance: float = 0.05,
) -> tuple[freepush.SimulatedPlant, list[pb.ControlReply]]:
    """The closed loop of examples/closed_loop_push.py, checking each reply."""
    plant = freepush.SimulatedPlant(client, config)
    replies: list[pb.ControlReply] = []
    with client.session(
        config, goal, goal_tolerance=tolerance, session_name="pytest-push", reply_timeout=30.0
    ) as s:
        seq = 0
        while plant.distance_to(goal) > tolerance and plant.time < time_limit - 1e-9:
            distance = plant.distance_to(goal)
            reply = s.step(plant.observation(seq, with_twist=with_twist))
            assert reply.seq == seq
            # The server measures the same distance from the observation.
            assert reply.goal_distance == pytest.approx(distance, abs=1e-9)
            assert not reply.contact_lost, f"contact lost at t = {plant.time:.1f} s: {reply}"
            replies.append(reply)
            plant.step(reply.v, reply.omega)
            seq += 1
    return plant, replies


@pytest.mark.parametrize("with_twist", [True, False], ids=["twist", "rates-from-poses"])
def test_closed_loop_push_reaches_the_goal(client: freepush.Client, with_twist: bool) -> None:
    goal = (CONTACT_X + 1.2, 0.2)
    plant, replies = push(client, {"mpc": {"deadline_ms": 200}}, goal, with_twist=with_twist)
    assert plant.distance_to(goal) <= 0.05, (
        f"{plant.distance_to(goal):.3f} m from the goal after {plant.time:.1f} s"
    )
    assert plant.time < 40.0
    assert len(replies) > 10
    planned = sum(r.source == pb.COMMAND_SOURCE_PLAN for r in replies)
    assert planned >= 0.9 * len(replies)
    # Lock-step: nothing was ever waiting behind a solve.
    assert replies[-1].dropped_observations == 0


def test_server_stops_the_robot_at_the_goal_and_on_lost_contact(client: freepush.Client) -> None:
    with client.session(None, (CONTACT_X, 0.0), reply_timeout=30.0) as s:
        at_goal = s.step(start_observation(0))
        assert at_goal.goal_reached and at_goal.source == pb.COMMAND_SOURCE_STOP
        assert (at_goal.v, at_goal.omega) == (0.0, 0.0)
    with client.session(None, (2.0, 0.0), reply_timeout=30.0) as s:
        far = freepush.observation(0, 0.0, (0.0, 0.0, 0.0), 0.0, 0.0, (CONTACT_X + 0.5, 0.0, 0.0))
        lost = s.step(far)
        assert lost.contact_lost and freepush.enum_name(lost, "status") == "contact_lost"
        assert lost.contact_separation == pytest.approx(0.5, abs=1e-6)


def test_set_goal_changes_the_goal_of_the_running_session(client: freepush.Client) -> None:
    with client.session(None, (1.5, 0.0), reply_timeout=30.0) as s:
        first = s.step(start_observation(0))
        assert first.goal_distance == pytest.approx(1.5 - CONTACT_X)
        s.set_goal((1.0, 0.5))
        assert (s.goal.x, s.goal.y) == (1.0, 0.5) and s.config.goal == s.goal
        second = s.step(start_observation(1, 0.1))
        assert second.seq == 1
        assert second.goal_distance == pytest.approx(math.hypot(1.0 - CONTACT_X, 0.5))


def test_a_path_session_reports_progress_and_refuses_bad_paths(client: freepush.Client) -> None:
    points = [(CONTACT_X, 0.0), (CONTACT_X + 1.0, 0.0), (CONTACT_X + 1.5, 0.5)]
    with client.session({"mpc": {"deadline_ms": 1000}}, path=points, reply_timeout=30.0) as s:
        first = s.step(start_observation(0))
        assert first.path_progress == pytest.approx(0.0)
        assert first.path_remaining == pytest.approx(1.0 + math.hypot(0.5, 0.5))
        assert first.lateral_error == pytest.approx(0.0, abs=1e-12)
        assert first.source == pb.COMMAND_SOURCE_PLAN and first.v >= 0.0
        s.set_goal((1.5, 0.0))
        second = s.step(start_observation(1, 0.1))
        assert second.path_remaining == 0.0 and s.config.HasField("goal")
    with client.session(None, path=[(0.5, 0.0), (0.5, 0.0)], reply_timeout=30.0) as s:
        with pytest.raises(freepush.FreepushError) as e:
            s.step(start_observation(0))
        assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT
        assert e.value.fields == ["path.points[1]"]


def test_stats_list_the_open_session_by_name(client: freepush.Client) -> None:
    with client.session(None, (1.5, 0.0), session_name="pytest-stats", reply_timeout=30.0) as s:
        s.step(start_observation(0))
        stats = client.stats()
        assert stats.active_sessions >= 1
        mine = [x for x in stats.sessions if x.name == "pytest-stats"]
        assert len(mine) == 1 and mine[0].solves == 1
    wait_until(
        lambda: all(x.name != "pytest-stats" for x in client.stats().sessions),
        10.0,
        "the closed session to leave the stats",
    )


def test_a_closed_session_refuses_further_steps(client: freepush.Client) -> None:
    s = client.session(None, (1.5, 0.0))
    s.step(start_observation(0))
    s.close()
    s.close()  # idempotent
    assert s.closed
    with pytest.raises(freepush.FreepushError) as e:
        s.step(start_observation(1, 0.1))
    assert e.value.code is grpc.StatusCode.FAILED_PRECONDITION


def test_newest_observation_wins_and_the_rest_are_counted(client: freepush.Client) -> None:
    """A burst on a raw stream: every observation is either answered or
    counted as dropped, and the newest is always answered."""
    n = 40
    requests: queue.SimpleQueue[pb.ControlRequest | None] = queue.SimpleQueue()
    requests.put(pb.ControlRequest(config=freepush.session_config(None, (1.5, 0.0))))
    for seq in range(n):
        requests.put(pb.ControlRequest(observation=start_observation(seq, 0.01 * seq, v=0.0)))
    requests.put(None)
    replies = list(client.stub.Control(iter(requests.get, None), timeout=60.0))
    seqs = [r.seq for r in replies]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    assert seqs[-1] == n - 1
    assert len(replies) + replies[-1].dropped_observations == n
    # The burst arrives within the first (cold) solve, so most are skipped.
    assert len(replies) < n


def test_connect_to_nothing_fails_with_unavailable() -> None:
    started = time.monotonic()
    with pytest.raises(freepush.FreepushError) as e:
        freepush.connect(f"127.0.0.1:{free_port()}", timeout=0.5)
    assert e.value.code is grpc.StatusCode.UNAVAILABLE
    assert time.monotonic() - started < 5.0
    # TLS options with a plain-text address: refused before dialling.
    with pytest.raises(freepush.FreepushError) as e:
        freepush.connect("http://127.0.0.1:1", ca=b"not used")
    assert e.value.code is grpc.StatusCode.INVALID_ARGUMENT


def test_http_scheme_is_accepted(server: ServerProcess) -> None:
    with freepush.connect(f"http://{server.address}", timeout=10.0) as c:
        assert c.address == server.address
        assert c.health() == "SERVING"


def test_closing_the_client_ends_its_sessions(server: ServerProcess) -> None:
    client = freepush.connect(server.address, timeout=10.0)
    session = client.session(None, (1.5, 0.0), reply_timeout=30.0)
    session.step(start_observation(0))
    client.close()
    with pytest.raises(freepush.FreepushError) as e:
        session.step(start_observation(1, 0.1))
    assert e.value.code is grpc.StatusCode.CANCELLED
    with pytest.raises(freepush.FreepushError) as e:
        client.stats()
    assert e.value.code is grpc.StatusCode.CANCELLED
    session.close()
