"""Plain values to messages, without a server."""

from __future__ import annotations

import json
import math
from pathlib import Path

import grpc
import pytest

import freepush
from freepush import pb
from freepush.convert import enum_short_name, enum_value, session_config, to_controls
from freepush.errors import BAD_REQUEST_TYPE_URL, bad_request_violations
from freepush.vendor import rpc_pb2


def refused(excinfo: pytest.ExceptionInfo[freepush.InputError]) -> str:
    e = excinfo.value
    assert e.code is grpc.StatusCode.INVALID_ARGUMENT
    assert len(e.field_violations) == 1
    return e.field_violations[0][0]


def test_full_config_dict_sets_every_section() -> None:
    c = freepush.to_config(
        {
            "robot": {"radius": 0.3, "v_max": 0.4, "omega_max": 0.6, "a_max": 0.7, "xi_max": 1.2},
            "object": {
                "depth": 0.4,
                "width": 0.6,
                "mass": 2,
                "inertia": 0.1,
                "mu": 0.3,
                "friction_steepness": 2.0,
                "friction_model": "isotropic",
            },
            "mpc": {
                "horizon": 20,
                "dt": 0.05,
                "substeps": 2,
                "q": [1, 1, 0.5],
                "r": [1e-3, 1e-3],
                "stage_position_weight": 0.1,
                "phi_max_deg": 45,
                "d_margin": 0.03,
                "min_push_force": 0.5,
                "deadline_ms": 80,
                "max_iter": 50,
                "hessian": "limited_memory",
                "tol": 1e-7,
            },
        }
    )
    assert c.robot.radius == 0.3 and c.robot.xi_max == 1.2
    assert c.object.mass == 2.0 and c.object.friction_model == pb.FRICTION_MODEL_ISOTROPIC
    assert c.mpc.horizon == 20 and list(c.mpc.q) == [1.0, 1.0, 0.5]
    assert c.mpc.hessian == pb.HESSIAN_LIMITED_MEMORY
    assert c.mpc.deadline_ms == 80.0


def test_adaptation_fields_map_by_name() -> None:
    c = freepush.to_config(
        {
            "adaptation": {
                "enabled": True,
                "window": 60,
                "min_samples": 30,
                "segment": 10,
                "min_speed": 0.05,
                "min_scale": 0.7,
                "max_scale": 1.5,
                "noise_m": 0.002,
                "prior_fraction": 0.5,
            }
        }
    )
    a = c.adaptation
    assert a.enabled and a.window == 60 and a.min_samples == 30 and a.segment == 10
    assert (a.min_speed, a.min_scale, a.max_scale) == (0.05, 0.7, 1.5)
    assert (a.noise_m, a.prior_fraction) == (0.002, 0.5)
    assert not c.HasField("mpc")
    partial = freepush.to_config({"adaptation": {"enabled": False}})
    assert partial.adaptation.HasField("enabled") and not partial.adaptation.enabled
    assert not partial.adaptation.HasField("window")
    with pytest.raises(freepush.InputError) as e:
        freepush.to_config({"adaptation": {"windw": 3}})
    assert refused(e) == "config.adaptation.windw"


def test_reply_carries_the_friction_estimate_field() -> None:
    reply = pb.ControlReply(friction_mu_estimate=0.45)
    assert reply.friction_mu_estimate == 0.45
    assert pb.ControlReply().friction_mu_estimate == 0.0


def test_unset_fields_stay_unset() -> None:
    c = freepush.to_config({"mpc": {"horizon": 12, "dt": None}})
    assert c.HasField("mpc") and not c.HasField("robot") and not c.HasField("object")
    assert c.mpc.HasField("horizon") and not c.mpc.HasField("dt")
    assert freepush.to_config(None) == pb.Config()


@pytest.mark.parametrize(
    ("value", "expected"),
    [
        ("exact", pb.HESSIAN_EXACT),
        ("EXACT", pb.HESSIAN_EXACT),
        ("limited_memory", pb.HESSIAN_LIMITED_MEMORY),
        ("HESSIAN_LIMITED_MEMORY", pb.HESSIAN_LIMITED_MEMORY),
        (1, pb.HESSIAN_EXACT),
    ],
)
def test_enum_names_map_by_prefix(value: object, expected: int) -> None:
    assert freepush.to_config({"mpc": {"hessian": value}}).mpc.hessian == expected


@pytest.mark.parametrize(
    ("value", "expected"),
    [
        ("free", pb.MPC_MODE_FREE),
        ("stable", pb.MPC_MODE_STABLE),
        ("MPC_MODE_STABLE", pb.MPC_MODE_STABLE),
        (None, pb.MPC_MODE_UNSPECIFIED),
    ],
)
def test_mpc_mode_maps_by_name(value: object, expected: int) -> None:
    c = freepush.to_config({"mpc": {"mode": value, "stable_contact_mu": 0.3}})
    assert c.mpc.mode == expected and c.mpc.stable_contact_mu == 0.3


def test_enum_mapping_is_generic_over_descriptors() -> None:
    friction = pb.DESCRIPTOR.enum_types_by_name["FrictionModel"]
    assert enum_value(friction, "tanh", "x") == pb.FRICTION_MODEL_TANH
    status = pb.DESCRIPTOR.enum_types_by_name["SolveStatus"]
    assert enum_short_name(status, pb.SOLVE_STATUS_DEADLINE_REACHED) == "deadline_reached"
    assert enum_short_name(status, 999) == "unknown(999)"
    assert freepush.enum_name(pb.ControlReply(source=pb.COMMAND_SOURCE_STOP), "source") == "stop"


def test_unknown_enum_name_is_refused_with_the_choices() -> None:
    with pytest.raises(freepush.InputError) as e:
        freepush.to_config({"mpc": {"hessian": "bfgs"}})
    assert refused(e) == "config.mpc.hessian"
    assert "exact, limited_memory" in str(e.value)
    with pytest.raises(freepush.InputError) as e:
        freepush.to_config({"object": {"friction_model": 7}})
    assert refused(e) == "config.object.friction_model"


@pytest.mark.parametrize(
    ("config", "field"),
    [
        ({"mpc": {"horizn": 3}}, "config.mpc.horizn"),
        ({"robot": {"radius": 0.3, "speed": 1}}, "config.robot.speed"),
        ({"objects": {}}, "config.objects"),
        ({"object": {"friction": "tanh"}}, "config.object.friction"),
    ],
)
def test_unknown_keys_are_refused_naming_the_dotted_path(config: dict, field: str) -> None:
    with pytest.raises(freepush.InputError) as e:
        freepush.to_config(config)
    assert refused(e) == field
    assert isinstance(e.value, ValueError) and isinstance(e.value, freepush.FreepushError)
    assert "unknown field" in e.value.field_violations[0][1]


@pytest.mark.parametrize(
    ("config", "field", "words"),
    [
        ({"mpc": {"horizon": 2.5}}, "config.mpc.horizon", "integer"),
        ({"mpc": {"horizon": -1}}, "config.mpc.horizon", ">= 0"),
        ({"mpc": {"horizon": True}}, "config.mpc.horizon", "integer"),
        ({"mpc": {"dt": "0.1"}}, "config.mpc.dt", "number"),
        ({"mpc": {"q": 1.0}}, "config.mpc.q", "list"),
        ({"mpc": {"q": [1, "x", 0]}}, "config.mpc.q[1]", "number"),
        ({"mpc": 5}, "config.mpc", "dict"),
        ({"mpc": {"max_iter": 2**40}}, "config.mpc.max_iter", ""),
    ],
)
def test_wrong_types_are_refused_naming_the_field(config: dict, field: str, words: str) -> None:
    with pytest.raises(freepush.InputError) as e:
        freepush.to_config(config)
    assert refused(e) == field
    assert words in str(e.value)


def test_integral_floats_are_accepted_for_integer_fields() -> None:
    assert freepush.to_config({"mpc": {"horizon": 20.0}}).mpc.horizon == 20


def test_messages_and_dicts_and_tuples_build_the_same_goal() -> None:
    expected = pb.Goal(x=1.5, y=-0.2, theta=0.1)
    assert freepush.to_goal(expected) == expected
    assert freepush.to_goal({"x": 1.5, "y": -0.2, "theta": 0.1}) == expected
    assert freepush.to_goal((1.5, -0.2, 0.1)) == expected
    assert freepush.to_goal([1.5, -0.2]) == pb.Goal(x=1.5, y=-0.2)
    with pytest.raises(freepush.InputError) as e:
        freepush.to_goal((1, 2, 3, 4))
    assert refused(e) == "goal"
    with pytest.raises(freepush.InputError) as e:
        freepush.to_goal(pb.Pose2D(x=1))
    assert "freepush.v1.Goal" in str(e.value)


def test_paths_from_lists_dicts_and_messages() -> None:
    expected = pb.Path(points=[pb.Waypoint(x=0.5, y=0.0), pb.Waypoint(x=1.5, y=0.2)])
    assert freepush.to_path([(0.5, 0.0), (1.5, 0.2)]) == expected
    assert freepush.to_path(expected) == expected
    full = freepush.to_path({"points": [(0.5, 0.0), (1.5, 0.2, 0.3)], "speed": 0.1, "finish": "hold"})
    assert full.speed == 0.1 and full.finish == pb.PATH_FINISH_HOLD
    assert full.points[1].HasField("theta") and not full.points[0].HasField("theta")
    with pytest.raises(freepush.InputError) as e:
        freepush.to_path({"points": [(0.5, 0.0)], "sped": 0.1})
    assert refused(e) == "path.sped"


def test_a_session_takes_a_goal_or_a_path_not_both() -> None:
    s = freepush.session_config(None, path=[(0.5, 0.0), (1.5, 0.0)])
    assert s.HasField("path") and not s.HasField("goal")
    with pytest.raises(freepush.InputError) as e:
        freepush.session_config(None, (1.0, 0.0), path=[(0.5, 0.0), (1.5, 0.0)])
    assert refused(e) == "path"
    with pytest.raises(freepush.InputError) as e:
        freepush.session_config(None)
    assert refused(e) == "goal"


def test_states_need_nine_values() -> None:
    assert list(freepush.to_state(range(9)).values) == [float(i) for i in range(9)]
    with pytest.raises(freepush.InputError) as e:
        freepush.to_state([0.0] * 8)
    assert refused(e) == "state.values"
    controls = to_controls([(0.1, 0.2), {"a": 0.3}, pb.ControlInput(xi=0.4)])
    assert [(u.a, u.xi) for u in controls] == [(0.1, 0.2), (0.3, 0.0), (0.0, 0.4)]


def test_observation_helper_fills_every_field() -> None:
    o = freepush.observation(
        7, 0.7, (0.1, 0.2, 0.3), 0.25, -0.1, (0.5, 0.2, 0.35), (0.2, 0.0, 0.01)
    )
    assert o.seq == 7 and o.client_time == 0.7
    assert (o.robot.x, o.robot.y, o.robot.theta) == (0.1, 0.2, 0.3)
    assert (o.v, o.omega) == (0.25, -0.1)
    assert (o.object.x, o.object.y, o.object.theta) == (0.5, 0.2, 0.35)
    assert o.HasField("object_twist") and o.object_twist.omega == 0.01
    without = freepush.observation(1, 0.0, (0, 0, 0), 0, 0, (0.463, 0, 0))
    assert without.HasField("robot") and without.HasField("object")
    assert not without.HasField("object_twist")
    as_dict = freepush.to_observation(
        {
            "seq": 1,
            "client_time": 0.0,
            "robot": (0, 0, 0),
            "v": 0,
            "omega": 0,
            "object": {"x": 0.463},
        }
    )
    assert as_dict == without


def test_session_config_takes_session_keys_from_the_dict_or_the_options() -> None:
    a = session_config(
        {"mpc": {"horizon": 20}, "goal_tolerance": 0.1, "session_name": "r1"}, goal=(1.5, 0.0)
    )
    b = session_config(
        {"mpc": {"horizon": 20}}, goal=(1.5, 0.0), goal_tolerance=0.1, session_name="r1"
    )
    assert a == b
    assert a.config.mpc.horizon == 20 and a.goal.x == 1.5 and a.goal_tolerance == 0.1
    assert not a.HasField("contact_tolerance") and not a.include_plan
    c = session_config(None, (1.0, 0.0), include_plan=True, contact_tolerance=0.02)
    assert c.include_plan and c.contact_tolerance == 0.02
    whole = session_config(c, goal=(2.0, 0.0))
    assert whole.goal.x == 2.0 and whole.include_plan


def test_session_config_says_what_a_miss_does() -> None:
    a = session_config({"on_miss": "stop", "max_reroute_travel": 3.0}, goal=(1.5, 0.0))
    b = session_config(None, (1.5, 0.0), on_miss="ON_MISS_STOP", max_reroute_travel=3.0)
    assert a == b
    assert a.on_miss == pb.ON_MISS_STOP and a.max_reroute_travel == 3.0
    default = session_config(None, (1.5, 0.0))
    assert default.on_miss == pb.ON_MISS_UNSPECIFIED
    assert not default.HasField("max_reroute_travel")


def test_session_config_refuses_unknown_keys_and_a_missing_goal() -> None:
    with pytest.raises(freepush.InputError) as e:
        session_config({"mpc": {}, "goal_tolerence": 0.1}, goal=(1, 0))
    assert refused(e) == "config.goal_tolerence"
    with pytest.raises(freepush.InputError) as e:
        session_config(None, goal=(1, 0), include_plans=True)
    assert refused(e) == "include_plans"
    with pytest.raises(freepush.InputError) as e:
        session_config({"mpc": {"horizon": 20}})
    assert refused(e) == "goal"


def test_load_config_reads_the_json_schema(tmp_path: Path) -> None:
    path = tmp_path / "config.json"
    path.write_text(json.dumps({"mpc": {"horizon": 15, "hessian": "exact"}, "object": {"mu": 0.3}}))
    c = freepush.load_config(path)
    assert c.mpc.horizon == 15 and c.mpc.hessian == pb.HESSIAN_EXACT and c.object.mu == 0.3
    path.write_text("{not json")
    with pytest.raises(freepush.InputError):
        freepush.load_config(path)


def test_bad_request_details_decode() -> None:
    bad = rpc_pb2.BadRequest(
        field_violations=[
            rpc_pb2.BadRequest.FieldViolation(field="config.mpc.horizon", description="too small")
        ]
    )
    status = rpc_pb2.Status(
        code=3,
        message="config.mpc.horizon: too small",
        details=[
            rpc_pb2.Any(type_url="type.googleapis.com/google.rpc.ErrorInfo", value=b"\x0a\x01x"),
            rpc_pb2.Any(type_url=BAD_REQUEST_TYPE_URL, value=bad.SerializeToString()),
        ],
    )
    assert bad_request_violations(status.SerializeToString()) == [
        ("config.mpc.horizon", "too small")
    ]
    assert bad_request_violations(b"\xff\xff garbage") == []


def test_object_pose_is_the_contact_geometry() -> None:
    s = freepush.plant.contact_offset(None)
    assert s == pytest.approx(0.386 / 2 + 0.27)
    assert freepush.object_pose([0.0] * 9, s) == pytest.approx((0.463, 0.0, 0.0))
    # Robot at (1, 2) facing +y, box turned by phi and offset d along the face.
    phi, d = 0.2, 0.05
    x, y, th = freepush.object_pose([1.0, 2.0, math.pi / 2, 0, 0, phi, d, 0, 0], s)
    rho = (s * math.cos(phi) + d * math.sin(phi), s * math.sin(phi) - d * math.cos(phi))
    assert (x, y) == pytest.approx((1.0 - rho[1], 2.0 + rho[0]))
    assert th == pytest.approx(math.pi / 2 + phi)


def test_object_twist_is_the_derivative_of_the_pose() -> None:
    s = 0.463
    x = [0.1, -0.2, 0.3, 0.25, 0.1, 0.15, 0.02, -0.05, 0.01]
    h = 1e-6
    # Move the state along its own rates for h (positions by their velocities).
    rates = {0: x[3] * math.cos(x[2]), 1: x[3] * math.sin(x[2]), 2: x[4], 5: x[7], 6: x[8]}
    ahead = list(x)
    for i, r in rates.items():
        ahead[i] += r * h
    p0, p1 = freepush.object_pose(x, s), freepush.object_pose(ahead, s)
    numeric = [(b - a) / h for a, b in zip(p0, p1, strict=True)]
    assert freepush.object_twist(x, s) == pytest.approx(numeric, abs=1e-5)
