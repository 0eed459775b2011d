"""Plain Python values to the service's proto messages.

Every public function here accepts either the generated message itself or a
plain value, and builds the message by walking the message's *descriptor*,
so fields added to ``freepush.proto`` are accepted without changes here:

* a **dict** sets fields by name (``{"mpc": {"horizon": 20}}``); unknown keys
  are refused with an :class:`~freepush.errors.InputError` naming the dotted
  path (``config.mpc.horizn``); a value of ``None`` leaves the field unset,
  so the server applies its default;
* an **enum** takes its full name (``"HESSIAN_EXACT"``), its name without the
  type's prefix in any case (``"exact"``, ``"limited_memory"``, ``"tanh"``),
  or its number;
* a **message** can also be given as a tuple or list, whose items set its
  fields in declaration order (``(x, y, theta)`` for a ``Pose2D`` or a
  ``Goal``, ``(a, xi)`` for a ``ControlInput``), or, for a message whose only
  field is repeated (``State``), as the list of that field's items.

The JSON configuration schema is the proto's own field names:
``{"robot": {"radius", "v_max", "omega_max", "a_max", "xi_max"},
"object": {"depth", "width", "mass", "inertia", "mu", "friction_steepness",
"friction_model", "contact_mu", "contact_steepness"}, "mpc": {"horizon",
"dt", "substeps", "q", "r",
"stage_position_weight", "contact_angle_weight", "phi_max_deg", "d_margin",
"min_push_force", "deadline_ms", "max_iter", "warm_iterations", "cold_iterations",
"truncate_violation", "hessian", "linear_solver", "tol", "path_weight",
"path_lag_fraction", "routes", "route_speed", "route_radius", "route_weight",
"route_finish_length", "route_finish_factor", "route_cruise_speed",
"route_approach_length", "route_terminal_weight", "mode", "stable_contact_mu",
"delay_periods", "estimate_delay"},
"adaptation": {"enabled", "window", "min_samples", "segment", "min_speed",
"min_scale", "max_scale", "noise_m", "prior_fraction"}}``, every field optional
(``"mode"`` is ``"free"`` or ``"stable"``, the stable-pushing baseline;
``"adaptation"`` is online friction adaptation, whose estimate replies carry
as ``friction_mu_estimate``; ``"delay_periods"`` and ``"estimate_delay"`` are
the robot's actuation delay, estimated online by default, which replies
carry as ``delay_periods``).
"""

from __future__ import annotations

import json
import numbers
import os
import re
from collections.abc import Mapping, Sequence
from typing import Any, TypeVar, Union, cast

from google.protobuf.descriptor import FieldDescriptor
from google.protobuf.message import Message

from freepush.errors import InputError
from freepush.v1 import freepush_pb2 as pb

M = TypeVar("M", bound=Message)

# Descriptors come from protobuf's Python or its upb (C) implementation, whose
# classes the type stubs do not unify: they are typed loosely here.
FieldDesc = Any
EnumDesc = Any
MessageDesc = Any

ConfigLike = Union[pb.Config, Mapping[str, Any], None]
GoalLike = Union[pb.Goal, Mapping[str, Any], Sequence[float]]
PathLike = Union[pb.Path, Mapping[str, Any], Sequence[Sequence[float]]]
StateLike = Union[pb.State, Sequence[float]]
ControlLike = Union[pb.ControlInput, Mapping[str, Any], Sequence[float]]
PoseLike = Union[pb.Pose2D, Mapping[str, Any], Sequence[float]]
TwistLike = Union[pb.Twist2D, Mapping[str, Any], Sequence[float]]
ObservationLike = Union[pb.Observation, Mapping[str, Any]]

#: Length of a model state ``[x_r, y_r, theta_r, v_r, omega_r, phi, d, phi_dot, d_dot]``.
STATE_SIZE = 9

_INT_TYPES = frozenset(
    {
        FieldDescriptor.TYPE_INT32,
        FieldDescriptor.TYPE_INT64,
        FieldDescriptor.TYPE_UINT32,
        FieldDescriptor.TYPE_UINT64,
        FieldDescriptor.TYPE_SINT32,
        FieldDescriptor.TYPE_SINT64,
        FieldDescriptor.TYPE_FIXED32,
        FieldDescriptor.TYPE_FIXED64,
        FieldDescriptor.TYPE_SFIXED32,
        FieldDescriptor.TYPE_SFIXED64,
    }
)
_UNSIGNED_TYPES = frozenset(
    {
        FieldDescriptor.TYPE_UINT32,
        FieldDescriptor.TYPE_UINT64,
        FieldDescriptor.TYPE_FIXED32,
        FieldDescriptor.TYPE_FIXED64,
    }
)
_FLOAT_TYPES = frozenset({FieldDescriptor.TYPE_DOUBLE, FieldDescriptor.TYPE_FLOAT})


def _join(path: str, name: str) -> str:
    return f"{path}.{name}" if path else name


def _is_repeated(field: FieldDesc) -> bool:
    # `is_repeated` is the newer spelling; `label` is deprecated in protobuf 6.
    repeated = getattr(field, "is_repeated", None)
    if isinstance(repeated, bool):
        return repeated
    return bool(field.label == FieldDescriptor.LABEL_REPEATED)


def _is_map(field: FieldDesc) -> bool:
    return bool(
        field.type == FieldDescriptor.TYPE_MESSAGE
        and field.message_type is not None
        and field.message_type.GetOptions().map_entry
    )


def _is_sequence(value: object) -> bool:
    return isinstance(value, Sequence) and not isinstance(value, (str, bytes, bytearray))


def _type_name(value: object) -> str:
    return type(value).__name__


# ---------- enums ----------


def enum_prefix(enum: EnumDesc) -> str:
    """The prefix of an enum's value names by the proto style guide:
    ``Hessian`` -> ``HESSIAN_``, ``FrictionModel`` -> ``FRICTION_MODEL_``."""
    return re.sub(r"(?<=[a-z0-9])(?=[A-Z])", "_", enum.name).upper() + "_"


def enum_short_name(enum: EnumDesc, number: int) -> str:
    """A value's name without the enum's prefix, in lower case
    (``SOLVE_STATUS_CONVERGED`` -> ``converged``); ``unknown(N)`` for a
    number the enum does not define (a newer server)."""
    value = enum.values_by_number.get(number)
    if value is None:
        return f"unknown({number})"
    prefix = enum_prefix(enum)
    name: str = value.name[len(prefix) :] if value.name.startswith(prefix) else value.name
    return name.lower()


def enum_name(message: Message, field: str) -> str:
    """The short name of an enum field's value:
    ``enum_name(reply, "status")`` -> ``"converged"``."""
    descriptor = message.DESCRIPTOR.fields_by_name[field]
    if descriptor.enum_type is None:
        raise TypeError(f"{message.DESCRIPTOR.name}.{field} is not an enum field")
    return enum_short_name(descriptor.enum_type, getattr(message, field))


def enum_value(enum: EnumDesc, value: object, path: str) -> int:
    """The number of an enum value given by full name, short name (any case)
    or number."""
    if isinstance(value, numbers.Integral) and not isinstance(value, bool):
        if int(value) in enum.values_by_number:
            return int(value)
    elif isinstance(value, str):
        prefix = enum_prefix(enum)
        for candidate in (value, prefix + value.upper(), value.upper()):
            found = enum.values_by_name.get(candidate)
            if found is not None:
                return int(found.number)
    choices = ", ".join(
        enum_short_name(enum, v.number) for v in enum.values if not v.name.endswith("_UNSPECIFIED")
    )
    raise InputError(path, f"unknown {enum.name} value {value!r} (expected one of: {choices})")


# ---------- scalars ----------


def _scalar(field: FieldDesc, value: object, path: str) -> object:
    t = field.type
    if t == FieldDescriptor.TYPE_ENUM:
        return enum_value(field.enum_type, value, path)
    if t == FieldDescriptor.TYPE_BOOL:
        if isinstance(value, bool):
            return value
        raise InputError(path, f"must be a bool, got {_type_name(value)} {value!r}")
    if t in _FLOAT_TYPES:
        if isinstance(value, numbers.Real) and not isinstance(value, bool):
            return float(value)
        raise InputError(path, f"must be a number, got {_type_name(value)} {value!r}")
    if t in _INT_TYPES:
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        if not isinstance(value, numbers.Integral) or isinstance(value, bool):
            raise InputError(path, f"must be an integer, got {_type_name(value)} {value!r}")
        value = int(value)
        if t in _UNSIGNED_TYPES and value < 0:
            raise InputError(path, f"must be >= 0, got {value}")
        return value
    if t == FieldDescriptor.TYPE_STRING:
        if isinstance(value, str):
            return value
        raise InputError(path, f"must be a string, got {_type_name(value)} {value!r}")
    if t == FieldDescriptor.TYPE_BYTES:
        if isinstance(value, (bytes, bytearray)):
            return bytes(value)
        raise InputError(path, f"must be bytes, got {_type_name(value)}")
    raise InputError(path, f"unsupported field type {t}")


# ---------- messages ----------


def _fill_positional(message: Message, values: Sequence[Any], path: str) -> None:
    fields: list[FieldDesc] = list(message.DESCRIPTOR.fields)
    if len(fields) == 1 and _is_repeated(fields[0]):
        _set_field(message, fields[0], values, _join(path, fields[0].name))
        return
    if len(values) > len(fields):
        names = ", ".join(f.name for f in fields)
        raise InputError(
            path,
            f"{message.DESCRIPTOR.name} has {len(fields)} fields ({names}), "
            f"got {len(values)} values",
        )
    for field, value in zip(fields, values, strict=False):  # fewer values: the rest unset
        if value is not None:
            _set_field(message, field, value, _join(path, field.name))


def fill_message(message: M, value: object, path: str) -> M:
    """Sets the fields of ``message`` from ``value`` (a message of the same
    type, a dict, or a tuple/list, see the module docs) and returns it."""
    descriptor: MessageDesc = message.DESCRIPTOR
    if isinstance(value, Message):
        if value.DESCRIPTOR.full_name != descriptor.full_name:
            raise InputError(
                path,
                f"expected a {descriptor.full_name} message, got {value.DESCRIPTOR.full_name}",
            )
        message.CopyFrom(cast(M, value))
        return message
    if isinstance(value, Mapping):
        for key, item in value.items():
            if not isinstance(key, str):
                raise InputError(path, f"keys must be strings, got {key!r}")
            field = descriptor.fields_by_name.get(key)
            if field is None:
                known = ", ".join(f.name for f in descriptor.fields)
                raise InputError(
                    _join(path, key),
                    f"unknown field of {descriptor.name} (known fields: {known})",
                )
            if item is not None:
                _set_field(message, field, item, _join(path, key))
        return message
    if _is_sequence(value):
        _fill_positional(message, cast(Sequence[Any], value), path)
        return message
    raise InputError(
        path,
        f"expected a {descriptor.name} message, a dict or a sequence, got {_type_name(value)}",
    )


def _set_field(message: Message, field: FieldDesc, value: object, path: str) -> None:
    if _is_map(field):
        if not isinstance(value, Mapping):
            raise InputError(path, f"must be a dict, got {_type_name(value)}")
        target = getattr(message, field.name)
        key_field = field.message_type.fields_by_name["key"]
        value_field = field.message_type.fields_by_name["value"]
        for k, v in value.items():
            key = _scalar(key_field, k, f"{path}[{k!r}]")
            if value_field.type == FieldDescriptor.TYPE_MESSAGE:
                fill_message(target[key], v, f"{path}[{k!r}]")
            else:
                target[key] = _scalar(value_field, v, f"{path}[{k!r}]")
        return
    if _is_repeated(field):
        if not _is_sequence(value):
            raise InputError(path, f"must be a list, got {_type_name(value)}")
        target = getattr(message, field.name)
        del target[:]
        for i, item in enumerate(cast(Sequence[Any], value)):
            item_path = f"{path}[{i}]"
            if field.type == FieldDescriptor.TYPE_MESSAGE:
                fill_message(target.add(), item, item_path)
            else:
                target.append(_scalar(field, item, item_path))
        return
    if field.type == FieldDescriptor.TYPE_MESSAGE:
        sub = getattr(message, field.name)
        sub.SetInParent()
        fill_message(sub, value, path)
        return
    scalar = _scalar(field, value, path)
    try:
        setattr(message, field.name, scalar)
    except (ValueError, TypeError) as e:  # for example an integer out of range
        raise InputError(path, str(e)) from None


def to_message(cls: type[M], value: object, path: str) -> M:
    """A new ``cls`` message from ``value`` (see :func:`fill_message`)."""
    return fill_message(cls(), value, path)


# ---------- the service's inputs ----------


def to_config(config: ConfigLike, path: str = "config") -> pb.Config:
    """A ``Config`` from a message, a dict of the JSON schema, or ``None``
    (every field unset: the server's defaults)."""
    if config is None:
        return pb.Config()
    return to_message(pb.Config, config, path)


def load_config(source: str | os.PathLike[str]) -> pb.Config:
    """A ``Config`` from a JSON file of the configuration schema."""
    with open(source, encoding="utf-8") as f:
        try:
            data = json.load(f)
        except json.JSONDecodeError as e:
            raise InputError("config", f"{os.fspath(source)}: invalid JSON: {e}") from None
    return to_config(data)


def to_goal(goal: GoalLike, path: str = "goal") -> pb.Goal:
    """A ``Goal`` from a message, a dict, or ``(x, y)`` / ``(x, y, theta)``."""
    return to_message(pb.Goal, goal, path)


def to_path(value: PathLike, path: str = "path") -> pb.Path:
    """A ``Path`` from a message, a dict (``{"points": [(x, y), ...],
    "speed": 0.15, "finish": "stop"}``) or a list of ``(x, y)`` /
    ``(x, y, theta)`` waypoints (the server's default speed, stopping at
    the end)."""
    if _is_sequence(value):
        value = {"points": value}
    return to_message(pb.Path, value, path)


def to_state(state: StateLike, path: str = "state") -> pb.State:
    """A ``State`` from a message or a sequence of its 9 values."""
    message = to_message(pb.State, state, path)
    if len(message.values) != STATE_SIZE:
        raise InputError(
            _join(path, "values"),
            f"must have {STATE_SIZE} values "
            "[x_r, y_r, theta_r, v_r, omega_r, phi, d, phi_dot, d_dot], "
            f"got {len(message.values)}",
        )
    return message


def to_controls(controls: Sequence[ControlLike], path: str = "controls") -> list[pb.ControlInput]:
    """``ControlInput`` messages from messages, dicts or ``(a, xi)`` pairs."""
    if not _is_sequence(controls):
        raise InputError(path, f"must be a list, got {_type_name(controls)}")
    return [to_message(pb.ControlInput, u, f"{path}[{i}]") for i, u in enumerate(controls)]


def to_observation(observation: ObservationLike, path: str = "observation") -> pb.Observation:
    """An ``Observation`` from a message or a dict (poses as dicts or
    ``(x, y, theta)``)."""
    return to_message(pb.Observation, observation, path)


def session_config(
    config: ConfigLike | pb.SessionConfig = None,
    goal: GoalLike | None = None,
    path: PathLike | None = None,
    **options: Any,
) -> pb.SessionConfig:
    """The first message of a control stream: pushing the box to ``goal``,
    or along ``path`` (see :func:`to_path`); exactly one of the two.

    ``config`` is a ``Config`` (message or dict) or a whole ``SessionConfig``
    (then ``goal`` and ``options`` override its fields). A dict may also
    carry the session-level keys next to its
    ``robot``/``object``/``mpc``/``adaptation`` sections (and ``goal``). ``options`` are the
    other ``SessionConfig`` fields: ``goal_tolerance`` (m, default 0.05),
    ``contact_tolerance`` (m, default 0.05), ``include_plan`` (replies carry
    the planned trajectories), ``on_miss`` (what a pose goal's miss does:
    ``"reroute"``, the default, or ``"stop"``), ``max_reroute_travel`` (m,
    default 10: the length of the new routes one goal may be given),
    ``session_name`` (free text for the server's logs and stats); unknown
    names are refused.
    """
    if isinstance(config, pb.SessionConfig):
        message = pb.SessionConfig()
        message.CopyFrom(config)
    elif isinstance(config, Mapping):
        # One dict may hold both levels: the Config sections and the session keys.
        config_fields = pb.Config().DESCRIPTOR.fields_by_name
        session_fields = pb.SessionConfig().DESCRIPTOR.fields_by_name
        sections = {k: v for k, v in config.items() if k in config_fields}
        session_keys = {k: v for k, v in config.items() if k not in config_fields}
        for key in session_keys:
            if key not in session_fields or key == "config":
                known = ", ".join(
                    [f.name for f in pb.Config().DESCRIPTOR.fields]
                    + [f.name for f in pb.SessionConfig().DESCRIPTOR.fields if f.name != "config"]
                )
                raise InputError(
                    _join("config", str(key)),
                    f"unknown field of Config or SessionConfig (known fields: {known})",
                )
        message = pb.SessionConfig(config=to_config(sections))
        fill_message(message, session_keys, "")
    else:
        message = pb.SessionConfig(config=to_config(config))
    if goal is not None:
        message.goal.CopyFrom(to_goal(goal))
    if path is not None:
        message.path.CopyFrom(to_path(path))
    for reserved in ("config", "goal", "path"):
        if reserved in options:
            raise InputError(reserved, "pass it as the positional argument, not as an option")
    fill_message(message, options, "")
    if message.HasField("goal") and message.HasField("path"):
        raise InputError("path", "give either goal or path, not both")
    if not (message.HasField("goal") or message.HasField("path")):
        raise InputError("goal", "is required (or a path)")
    return message


def observation(
    seq: int,
    time: float,
    robot: PoseLike,
    v: float,
    omega: float,
    object: PoseLike,  # noqa: A002 - the proto's field name
    object_twist: TwistLike | None = None,
) -> pb.Observation:
    """One measurement of the robot and the box, numbered ``seq``.

    Args:
        seq: the observation's number; its reply carries the same ``seq``.
        time: the client's clock, s (differences between observations give
            the rates when ``object_twist`` is absent).
        robot: the robot's pose ``(x, y, theta)`` in the world frame.
        v: the robot's forward speed, m/s.
        omega: the robot's turn rate, rad/s.
        object: the box's pose ``(x, y, theta)`` in the world frame.
        object_twist: optionally the box's world-frame twist ``(vx, vy, omega)``.
    """
    fields: dict[str, Any] = {
        "seq": seq,
        "client_time": time,
        "robot": robot,
        "v": v,
        "omega": omega,
        "object": object,
    }
    if object_twist is not None:
        fields["object_twist"] = object_twist
    return to_observation(fields)
