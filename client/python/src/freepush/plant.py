"""A stand-in for a real robot: the pushing model rolled forward by the
server's ``Simulate`` RPC, and what a robot stack would measure of it.

Each control period the plant turns a velocity command ``(v, omega)`` into
the constant accelerations that reach it at the end of the period,
``a = (v - v_r) / dt`` and ``xi = (omega - omega_r) / dt``, and asks the
server for the state one period later, the same way the Rust client's
embedded plant tracks commands. It exists for examples and tests; a real
deployment measures the robot and the box instead.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from freepush.client import Client
from freepush.convert import ConfigLike, GoalLike, observation, to_config, to_goal, to_state
from freepush.v1 import freepush_pb2 as pb

#: Server defaults of the geometry and the sampling time (see freepush.proto).
DEFAULT_RADIUS = 0.27
DEFAULT_DEPTH = 0.386
DEFAULT_DT = 0.1

Pose = tuple[float, float, float]


def contact_offset(config: ConfigLike = None) -> float:
    """``s = depth / 2 + radius``: the distance from the robot's centre to the
    box's centre along the pushing direction when they touch, m."""
    c = to_config(config)
    radius = c.robot.radius if c.robot.HasField("radius") else DEFAULT_RADIUS
    depth = c.object.depth if c.object.HasField("depth") else DEFAULT_DEPTH
    return depth / 2 + radius


def sampling_time(config: ConfigLike = None) -> float:
    """The MPC's sampling time a configuration means, s."""
    c = to_config(config)
    return c.mpc.dt if c.mpc.HasField("dt") else DEFAULT_DT


def object_pose(state: Sequence[float], s: float) -> Pose:
    """The box's world pose ``(x, y, theta)`` of a model state
    ``[x_r, y_r, theta_r, v_r, omega_r, phi, d, phi_dot, d_dot]``:
    ``p_o = p_r + R(theta_r + phi) [s, -d]``, ``theta_o = theta_r + phi``."""
    x, y, theta, _, _, phi, d = state[:7]
    psi = theta + phi
    c, sn = math.cos(psi), math.sin(psi)
    return (x + c * s + sn * d, y + sn * s - c * d, psi)


def object_twist(state: Sequence[float], s: float) -> Pose:
    """The box's world-frame twist ``(vx, vy, omega)`` of a model state (the
    time derivative of :func:`object_pose`)."""
    theta, v, omega, phi, d, phi_dot, d_dot = (
        state[2],
        state[3],
        state[4],
        state[5],
        state[6],
        state[7],
        state[8],
    )
    psi = theta + phi
    c, sn = math.cos(psi), math.sin(psi)
    psi_dot = omega + phi_dot
    rx, ry = c * s + sn * d, sn * s - c * d
    return (
        v * math.cos(theta) - psi_dot * ry + sn * d_dot,
        v * math.sin(theta) + psi_dot * rx - c * d_dot,
        psi_dot,
    )


class SimulatedPlant:
    """The robot and the box, simulated by the server's ``Simulate`` RPC.

    Args:
        client: the connection whose ``Simulate`` rolls the model forward.
        config: the configuration of the model (the same one the MPC
            session uses, so plant and controller agree on the physics).
        state: the start state (9 values); default: at rest at the origin
            facing +x, pushing the middle of the face.
        dt: the control period, s; default the configuration's ``mpc.dt``.
    """

    def __init__(
        self,
        client: Client,
        config: ConfigLike = None,
        state: Sequence[float] | None = None,
        dt: float | None = None,
    ) -> None:
        self._client = client
        self.config = to_config(config)
        self.state: list[float] = list(to_state(state if state is not None else [0.0] * 9).values)
        self.dt = sampling_time(self.config) if dt is None else dt
        self.s = contact_offset(self.config)
        self.time = 0.0

    def object_pose(self) -> Pose:
        return object_pose(self.state, self.s)

    def robot_pose(self) -> Pose:
        return (self.state[0], self.state[1], self.state[2])

    def distance_to(self, goal: GoalLike) -> float:
        """The box centre's distance to ``goal``, m."""
        g = to_goal(goal)
        x, y, _ = self.object_pose()
        return math.hypot(x - g.x, y - g.y)

    def observation(self, seq: int, with_twist: bool = True) -> pb.Observation:
        """What the robot measures now, numbered ``seq``; ``with_twist=False``
        leaves the box's twist out (the server then derives it from
        consecutive observations)."""
        return observation(
            seq,
            self.time,
            robot=self.robot_pose(),
            v=self.state[3],
            omega=self.state[4],
            object=self.object_pose(),
            object_twist=object_twist(self.state, self.s) if with_twist else None,
        )

    def step(self, v: float, omega: float) -> None:
        """Applies the velocity command ``(v, omega)`` for one period."""
        a = (v - self.state[3]) / self.dt
        xi = (omega - self.state[4]) / self.dt
        reply = self._client.simulate(self.config, self.state, [(a, xi)], self.dt)
        self.state = list(reply.states[-1].values)
        self.time += self.dt
