"""Python client of freepush, the real-time MPC service for pushing a box
with a differential-drive robot.

>>> import freepush
>>> client = freepush.connect("127.0.0.1:50051")            # doctest: +SKIP
>>> with client.session({"mpc": {"horizon": 20}}, goal=(1.5, 0.0)) as s:  # doctest: +SKIP
...     reply = s.step(freepush.observation(0, 0.0, (0, 0, 0), 0, 0, (0.463, 0, 0)))
...     print(reply.v, reply.omega)

The generated messages are in :mod:`freepush.pb` (``freepush.v1`` of
``freepush.proto``, generated when the package is built), the stub in
:mod:`freepush.pb_grpc`.
"""

from freepush.client import Client, ConnectOptions, connect
from freepush.convert import (
    enum_name,
    load_config,
    observation,
    session_config,
    to_config,
    to_goal,
    to_path,
    to_observation,
    to_state,
)
from freepush.errors import FreepushError, InputError
from freepush.plant import SimulatedPlant, object_pose, object_twist
from freepush.session import Session, place
from freepush.v1 import freepush_pb2 as pb
from freepush.v1 import freepush_pb2_grpc as pb_grpc

__version__ = "0.1.0"

__all__ = [
    "Client",
    "ConnectOptions",
    "FreepushError",
    "InputError",
    "Session",
    "SimulatedPlant",
    "connect",
    "enum_name",
    "load_config",
    "object_pose",
    "object_twist",
    "observation",
    "pb",
    "pb_grpc",
    "place",
    "session_config",
    "to_config",
    "to_goal",
    "to_path",
    "to_observation",
    "to_state",
]
