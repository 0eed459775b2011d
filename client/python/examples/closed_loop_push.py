#!/usr/bin/env python3
"""Closed-loop push through a freepush server.

The robot starts at the origin facing +x, touching the middle of the box's
face; the goal is ``--distance`` metres ahead of the box (``--bearing``
degrees to the left). Each control period the simulated plant (the
server's own ``Simulate`` RPC standing in for a robot) is observed, the
observation goes to the MPC session, and the reply's velocity command is
applied for one period. Progress is printed once per simulated second.

Exits 0 when the box's centre gets within the goal tolerance, 1 when the
simulated time limit passes first, 2 on a server error.

    freepush-server serve --listen 127.0.0.1:50051 &
    python examples/closed_loop_push.py --server 127.0.0.1:50051
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import freepush


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--server", default="127.0.0.1:50051", help="server address (host:port)")
    p.add_argument("--distance", type=float, default=1.2, help="goal distance ahead of the box, m")
    p.add_argument("--bearing", type=float, default=10.0, help="goal bearing, degrees to the left")
    p.add_argument("--time-limit", type=float, default=40.0, help="simulated time limit, s")
    p.add_argument("--tolerance", type=float, default=0.05, help="goal tolerance, m")
    p.add_argument("--horizon", type=int, default=None, help="MPC horizon (default: the server's)")
    p.add_argument(
        "--deadline-ms", type=float, default=None, help="solve deadline, ms (default: the server's)"
    )
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    config = {"mpc": {"horizon": args.horizon, "deadline_ms": args.deadline_ms}}
    try:
        client = freepush.connect(args.server, timeout=10.0)
    except freepush.FreepushError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    with client:
        plant = freepush.SimulatedPlant(client, config)
        x0, y0, th0 = plant.object_pose()
        bearing = math.radians(args.bearing) + th0
        goal = (x0 + args.distance * math.cos(bearing), y0 + args.distance * math.sin(bearing))
        print(
            f"pushing the box from ({x0:.3f}, {y0:.3f}) to ({goal[0]:.3f}, {goal[1]:.3f}), "
            f"{args.distance:.2f} m at {args.bearing:.0f} deg, dt = {plant.dt:g} s, "
            f"server {client.address}"
        )
        steps_per_second = max(1, round(1.0 / plant.dt))
        started = time.monotonic()
        round_trips: list[float] = []
        reply = None
        try:
            with client.session(
                config,
                goal,
                goal_tolerance=args.tolerance,
                session_name="closed_loop_push.py",
                reply_timeout=30.0,
            ) as session:
                seq = 0
                error = plant.distance_to(goal)
                while error > args.tolerance and plant.time < args.time_limit - 1e-9:
                    sent = time.perf_counter()
                    reply = session.step(plant.observation(seq))
                    round_trips.append((time.perf_counter() - sent) * 1e3)
                    plant.step(reply.v, reply.omega)
                    error = plant.distance_to(goal)
                    seq += 1
                    if seq % steps_per_second == 0:
                        ox, oy, oth = plant.object_pose()
                        print(
                            f"t = {plant.time:5.1f} s  box ({ox:6.3f}, {oy:6.3f}, "
                            f"{math.degrees(oth):6.1f} deg)  to goal {error:.3f} m  "
                            f"cmd v = {reply.v:5.3f} m/s omega = {reply.omega:6.3f} rad/s  "
                            f"{freepush.enum_name(reply, 'status')}, "
                            f"solve {reply.solve_time_us / 1e3:.1f} ms"
                        )
                reconnects = session.reconnects
        except freepush.FreepushError as e:
            print(f"error: {e}", file=sys.stderr)
            for field, description in e.field_violations:
                print(f"  {field}: {description}", file=sys.stderr)
            return 2
        wall = time.monotonic() - started
        round_trips.sort()
        p50 = round_trips[len(round_trips) // 2] if round_trips else float("nan")
        dropped = reply.dropped_observations if reply is not None else 0
        if error <= args.tolerance:
            print(
                f"reached the goal: {error:.3f} m from it after {plant.time:.1f} s simulated "
                f"({seq} steps, {wall:.1f} s wall, round trip p50 {p50:.1f} ms, "
                f"{reconnects} reconnects, {dropped} dropped)"
            )
            return 0
        print(
            f"did not reach the goal within {args.time_limit:g} s simulated: "
            f"{error:.3f} m from it ({seq} steps, {wall:.1f} s wall)"
        )
        return 1


if __name__ == "__main__":
    sys.exit(main())
