#!/usr/bin/env python3
"""SKETCH, UNTESTED: a ROS 2 node driving a robot with a freepush server.

    !!! This file has never been run. ROS 2 (rclpy and its message packages)
    !!! is not installable on the machine the freepush client was developed
    !!! on, so only Python's compiler has checked it. Treat it as a starting
    !!! point to adapt and test on a robot, not as a working node.

What the node needs
-------------------
Subscriptions (all poses in one fixed frame, e.g. ``odom``; transform the box
pose with tf2 first if your perception reports it in another frame):

* ``odom`` (``nav_msgs/msg/Odometry``): the robot's pose
  (``pose.pose``) and its velocities in the body frame (``twist.twist.linear.x``
  is the forward speed v, ``twist.twist.angular.z`` the turn rate omega).
  Its header stamp is used as the observation's ``client_time``.
* ``box_pose`` (``geometry_msgs/msg/PoseStamped``): the box's centre and yaw
  (motion capture, or a perception node tracking the box).
* ``push_goal`` (``geometry_msgs/msg/PoseStamped``, optional): a new object
  goal; changes the goal of the running session.

Publication:

* ``cmd_vel`` (``geometry_msgs/msg/Twist``): ``linear.x`` = v, ``angular.z``
  = omega, one per control period, and zeros from the watchdog.

Parameters: ``server`` (``host:port``), ``goal_x``/``goal_y`` (m, the
object goal), ``budget_ms`` (the longest wait for a reply before the
watchdog stops the robot; keep it below the control period plus the
deadline), ``config_json`` (optional path to a configuration file, the
schema of :func:`freepush.load_config`; its ``mpc.dt`` is the control
period, default 0.1 s), ``session_name``.

Design
------
The control loop runs in its own thread, because ``Session.step`` blocks
until the reply: each period it takes the newest odometry and box pose,
sends them as one observation and publishes the reply's command. Since the
loop waits for each reply before sending the next observation, the server's
"newest observation wins" rule never drops one. A ROS timer is the watchdog:
while an observation has waited longer than ``budget_ms`` for its reply (a
slow solve, a restarting server: the session reconnects by itself), or no
command was published for two periods (the loop thread died), it publishes
zero velocity at 50 Hz.

Run (after ``pip install client/python`` in the ROS environment)::

    ros2 run <your_package> ros2_node_sketch --ros-args -p server:=127.0.0.1:50051 \
        -p goal_x:=2.0 -p goal_y:=0.5
"""

from __future__ import annotations

import math
import threading
import time

import grpc
import rclpy
from geometry_msgs.msg import PoseStamped, Twist
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data

import freepush

WATCHDOG_PERIOD_S = 0.02


def yaw_of(q: object) -> float:
    """The yaw of a ``geometry_msgs/Quaternion``."""
    x, y, z, w = q.x, q.y, q.z, q.w  # type: ignore[attr-defined]
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def stamp_seconds(stamp: object) -> float:
    return stamp.sec + stamp.nanosec * 1e-9  # type: ignore[attr-defined]


class FreePushController(Node):
    def __init__(self) -> None:
        super().__init__("freepush_controller")
        self.declare_parameter("server", "127.0.0.1:50051")
        self.declare_parameter("goal_x", 1.5)
        self.declare_parameter("goal_y", 0.0)
        self.declare_parameter("budget_ms", 150.0)
        self.declare_parameter("config_json", "")
        self.declare_parameter("session_name", "ros2")

        config_path = self.get_parameter("config_json").value
        self.config = freepush.load_config(config_path) if config_path else freepush.to_config(None)
        self.period = freepush.plant.sampling_time(self.config)
        self.budget = float(self.get_parameter("budget_ms").value) / 1e3
        goal = (
            float(self.get_parameter("goal_x").value),
            float(self.get_parameter("goal_y").value),
        )

        self.client = freepush.connect(str(self.get_parameter("server").value), timeout=10.0)
        self.session = self.client.session(
            self.config,
            goal,
            session_name=str(self.get_parameter("session_name").value),
        )

        self.lock = threading.Lock()
        self.odom: Odometry | None = None
        self.box: PoseStamped | None = None
        self.pending_goal: tuple[float, float] | None = None
        self.waiting_since: float | None = None  # monotonic time of the unanswered observation
        self.last_command = time.monotonic()
        self.stopping = threading.Event()

        self.cmd_pub = self.create_publisher(Twist, "cmd_vel", 10)
        self.create_subscription(Odometry, "odom", self.on_odom, qos_profile_sensor_data)
        self.create_subscription(PoseStamped, "box_pose", self.on_box, qos_profile_sensor_data)
        self.create_subscription(PoseStamped, "push_goal", self.on_goal, 10)
        self.create_timer(WATCHDOG_PERIOD_S, self.watchdog)

        self.loop = threading.Thread(target=self.control_loop, name="freepush-control", daemon=True)
        self.loop.start()
        self.get_logger().info(
            f"pushing to {goal} via {self.client.address}, period {self.period:g} s, "
            f"budget {self.budget * 1e3:.0f} ms"
        )

    # ---------- inputs ----------

    def on_odom(self, msg: Odometry) -> None:
        with self.lock:
            self.odom = msg

    def on_box(self, msg: PoseStamped) -> None:
        with self.lock:
            self.box = msg

    def on_goal(self, msg: PoseStamped) -> None:
        with self.lock:
            self.pending_goal = (msg.pose.position.x, msg.pose.position.y)

    # ---------- the loop ----------

    def observation(self, seq: int) -> freepush.pb.Observation | None:
        """The newest measurements as one observation (None until both came)."""
        with self.lock:
            odom, box = self.odom, self.box
        if odom is None or box is None:
            return None
        p = odom.pose.pose
        return freepush.observation(
            seq,
            stamp_seconds(odom.header.stamp),
            robot=(p.position.x, p.position.y, yaw_of(p.orientation)),
            v=odom.twist.twist.linear.x,
            omega=odom.twist.twist.angular.z,
            object=(box.pose.position.x, box.pose.position.y, yaw_of(box.pose.orientation)),
        )

    def control_loop(self) -> None:
        seq = 0
        next_tick = time.monotonic()
        while rclpy.ok() and not self.stopping.is_set():
            next_tick += self.period
            with self.lock:
                goal, self.pending_goal = self.pending_goal, None
            if goal is not None:
                self.session.set_goal(goal)
            obs = self.observation(seq)
            if obs is not None:
                self.waiting_since = time.monotonic()
                try:
                    reply = self.session.step(obs, timeout=self.budget)
                except freepush.FreepushError as e:
                    self.publish(0.0, 0.0)
                    self.get_logger().warning(f"no command for observation {seq}: {e}")
                    if not (e.code is grpc.StatusCode.DEADLINE_EXCEEDED or e.is_transport()):
                        self.get_logger().error("giving up: the server refused the session")
                        return
                else:
                    self.publish(reply.v, reply.omega)
                    if reply.goal_reached:
                        self.get_logger().info("goal reached", once=True)
                finally:
                    self.waiting_since = None
                seq += 1
            time.sleep(max(0.0, next_tick - time.monotonic()))

    def publish(self, v: float, omega: float) -> None:
        cmd = Twist()
        cmd.linear.x = float(v)
        cmd.angular.z = float(omega)
        self.cmd_pub.publish(cmd)
        self.last_command = time.monotonic()

    def watchdog(self) -> None:
        """Zero velocity while a reply is overdue or the loop went quiet."""
        now = time.monotonic()
        waiting = self.waiting_since
        overdue = waiting is not None and now - waiting > self.budget
        quiet = now - self.last_command > 2.0 * self.period
        if overdue or quiet:
            self.cmd_pub.publish(Twist())

    def shutdown(self) -> None:
        self.stopping.set()
        self.loop.join(timeout=2.0 * self.period + self.budget)
        self.cmd_pub.publish(Twist())
        self.session.close()
        self.client.close()


def main() -> None:
    rclpy.init()
    node = FreePushController()
    try:
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    finally:
        node.shutdown()
        node.destroy_node()
        rclpy.shutdown()


if __name__ == "__main__":
    main()
