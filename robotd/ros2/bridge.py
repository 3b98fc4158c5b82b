"""The ROS 2 bridge (docs/ros2.md): robotd's topics as rmw_zenoh publications, cmd_vel as cmd/twist.

Per robot, under the namespace ``/<robot>`` (or the one given), one ROS node ``robotd``:

====================  =============================================  ====================
ROS topic             type                                           from robotd
====================  =============================================  ====================
``odom``              nav_msgs/msg/Odometry (odom -> base_link)      ``odom`` (robotd.odom/1)
``/tf``               tf2_msgs/msg/TFMessage                         ``odom``
``twist``             geometry_msgs/msg/TwistWithCovarianceStamped   ``estimate/<filter.kind>``
``joint_states``      sensor_msgs/msg/JointState                     ``wheels``
``cmd_vel`` (taken)   TwistStamped (Jazzy), Twist (Humble)           put on ``cmd/twist``
====================  =============================================  ====================

A cmd_vel becomes ``{"vx": linear.x, "wz": angular.z}`` on ``robotd/<robot>/cmd/twist``,
so the daemon's own gate decides, as for any twist: commands off by default, the limits,
the timeout. Stamps are the robot's (``stamp`` of each message). Zenoh callbacks never
block: samples queue for `Ros2Bridge.run`'s thread; cmd_vel is forwarded with a put that
drops under congestion rather than waits.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from robotd import messages
from robotd.bus import OFFLINE, SAMPLE, Event, RobotBus
from robotd.errors import InputError, RobotdError
from robotd.ros2 import rmw, rosmsg

_log = logging.getLogger("robotd.ros2")

NODE_NAME = "robotd"
ODOM_TOPIC = "odom"
TF_TOPIC = "/tf"
TWIST_TOPIC = "twist"
JOINTS_TOPIC = "joint_states"
CMD_VEL_TOPIC = "cmd_vel"


def cmd_vel_type(distro: str) -> rosmsg.RosType:
    """geometry_msgs/msg/TwistStamped on Jazzy and later, Twist on Humble."""
    return rosmsg.TWIST_STAMPED if distro == "jazzy" else rosmsg.TWIST


def twist_command(payload: bytes, distro: str) -> messages.TwistCommand:
    """A cmd_vel payload as robotd's twist (vx = linear.x, wz = angular.z); InputError if bad."""
    if distro == "jazzy":
        t = rosmsg.decode_twist_stamped(payload)[2]
    else:
        t = rosmsg.decode_twist(payload)
    vx, wz = t.linear[0], t.angular[2]
    if not (math.isfinite(vx) and math.isfinite(wz)):
        raise InputError(f"cmd_vel: linear.x {vx!r} and angular.z {wz!r} must be finite")
    return messages.TwistCommand(vx=vx, wz=wz)


@dataclass
class _Pub:
    """One rmw_zenoh publication: its Zenoh publisher, liveliness token, GID, sequence."""

    publisher: Any
    token: Any
    gid: bytes
    seq: int = 1

    def put(self, payload: bytes) -> None:
        att = rmw.attachment(self.seq, time.time_ns(), self.gid)
        self.seq += 1
        self.publisher.put(payload, attachment=att)

    def close(self) -> None:
        for h in (self.publisher, self.token):
            with contextlib.suppress(Exception):
                h.undeclare()


@dataclass
class RobotLink:
    """One robot's ROS node: its publications, its cmd_vel subscription, what it knows."""

    robot: str
    namespace: str
    pubs: dict[str, _Pub] = field(default_factory=dict)
    handles: list[Any] = field(default_factory=list)  # node token, cmd_vel subscriber + token
    counts_per_rev: int = 1920
    primary: str = "ukf"
    forwarded: int = 0  # cmd_vel put on cmd/twist
    refused: int = 0  # cmd_vel dropped at the bridge
    bad: int = 0  # robot messages that did not decode

    def close(self) -> None:
        for p in self.pubs.values():
            p.close()
        for h in self.handles:
            with contextlib.suppress(Exception):
                h.undeclare()
        self.pubs.clear()
        self.handles.clear()


class Ros2Bridge:
    """robotd robots <-> ROS 2 nodes through rmw_zenoh's format, on one Zenoh session."""

    def __init__(
        self,
        session: Any,
        *,
        domain: int = 0,
        distro: str = "jazzy",
        robots: tuple[str, ...] = (),
        namespace: str | None = None,
        fetch_config: bool = True,
        robot_config: Mapping[str, Any] | None = None,
    ) -> None:
        """`robot_config`: the robots' config as `config.to_dict` gives it, instead of
        asking each robot's ``config`` queryable (the daemon's own, in-process)."""
        if distro not in rmw.DISTROS:
            raise InputError(f"--distro must be one of {', '.join(rmw.DISTROS)}, got {distro!r}")
        if not 0 <= int(domain) <= 232:
            raise InputError(f"--domain must be a ROS domain id in 0-232, got {domain}")
        if namespace is not None and len(robots) != 1:
            raise InputError("--namespace needs exactly one --robot")
        if namespace is not None and not namespace.startswith("/"):
            namespace = "/" + namespace
        self.session = session
        self.domain = int(domain)
        self.distro = distro
        self.namespace = namespace
        self.fetch = fetch_config
        self.robot_config = robot_config
        self.bus = RobotBus(session, robots)
        self.links: dict[str, RobotLink] = {}
        self._zid = str(session.info.zid())
        self._next_id = 1
        self._lock = threading.Lock()  # links are read by cmd_vel callbacks

    # -- lifecycle ------------------------------------------------------------------------

    def start(self) -> Ros2Bridge:
        self.bus.start()
        return self

    def close(self) -> None:
        self.bus.close()
        with self._lock:
            for link in self.links.values():
                link.close()
            self.links.clear()

    def run(self, *, stop: threading.Event | None = None, duration_s: float | None = None) -> int:
        """Bridge until `stop` is set or `duration_s` passes (`RobotBus.pump`); 0."""
        self.bus.pump(self.handle, stop=stop, duration_s=duration_s, poll_s=0.1)
        return 0

    # -- events ---------------------------------------------------------------------------

    def handle(self, ev: Event) -> None:
        """Take one bus event (the bridge's own thread)."""
        if ev.kind == OFFLINE:
            with self._lock:
                link = self.links.pop(ev.robot, None)
            if link is not None:
                link.close()
                _log.info("%s went offline: its ROS node is gone", ev.robot)
            return
        if ev.kind == SAMPLE and (not ev.leaf or ev.leaf[0] == messages.CMD):
            return  # commands to a robot (ours among them) are not its topics
        link = self.links.get(ev.robot) or self._open(ev.robot)
        if ev.kind != SAMPLE:
            return
        try:
            self._publish(link, ev)
        except (InputError, ValueError, KeyError, TypeError) as e:
            link.bad += 1
            if link.bad <= 3 or link.bad % 100 == 0:
                _log.warning("%s: not bridged (%d so far): %s", ev.key, link.bad, e)

    def _publish(self, link: RobotLink, ev: Event) -> None:
        leaf = ev.leaf
        if leaf == (messages.WHEELS,):
            w = messages.Wheels.decode(ev.payload)
            k = 2.0 * math.pi / link.counts_per_rev
            link.pubs[JOINTS_TOPIC].put(
                rosmsg.encode_joint_state(w.stamp, w.wheels, [c * k for c in w.counts], w.speed)
            )
        elif leaf == (messages.ESTIMATE, link.primary):
            e = messages.Estimate.decode(ev.payload)
            link.pubs[TWIST_TOPIC].put(
                rosmsg.encode_twist_with_covariance_stamped(e.stamp, "base_link", e.mean, e.cov)
            )
        elif leaf == (messages.ODOM,):
            o = messages.Odom.decode(ev.payload)
            stamp, p = odom_planar(o)
            parent, child = o.frame_id, o.child_frame_id
            link.pubs[ODOM_TOPIC].put(rosmsg.encode_odometry(stamp, parent, child, p))
            tf = rosmsg.PlanarTransform(stamp, parent, child, p.x_m, p.y_m, p.yaw_rad)
            link.pubs[TF_TOPIC].put(rosmsg.encode_tf([tf]))

    # -- declarations ---------------------------------------------------------------------

    def _eid(self) -> int:
        n = self._next_id
        self._next_id += 1
        return n

    def _open(self, robot: str) -> RobotLink:
        ns = self.namespace or f"/{robot}"
        link = RobotLink(robot, ns)
        if self.fetch or self.robot_config is not None:
            try:
                cfg = self.robot_config or self.bus.fetch_config(robot, timeout_s=2.0)
                link.counts_per_rev = int(cfg["encoders"]["counts_per_rev"])
                link.primary = str(cfg["filter"]["kind"])
            except (RobotdError, KeyError, TypeError, ValueError) as e:
                _log.warning("%s: config not read (%s); assuming 1920 counts/rev, ukf", robot, e)
        node = rmw.Node(self.domain, self._zid, self._eid(), ns, NODE_NAME)
        link.handles.append(self.session.liveliness().declare_token(node.token()))
        outs = (
            (ODOM_TOPIC, rosmsg.ODOMETRY, 10),
            (TF_TOPIC, rosmsg.TF_MESSAGE, 100),
            (TWIST_TOPIC, rosmsg.TWIST_WITH_COVARIANCE_STAMPED, 10),
            (JOINTS_TOPIC, rosmsg.JOINT_STATE, 10),
        )
        for name, t, depth in outs:
            topic = rmw.resolve(ns, name)
            tok = node.entity_token(
                self._eid(), rmw.PUBLISHER, topic, t, self.distro, rmw.QoS(depth=depth)
            )
            link.pubs[name] = _Pub(
                self.session.declare_publisher(
                    rmw.data_key(self.domain, topic, t, self.distro),
                    congestion_control=_drop(),
                ),
                self.session.liveliness().declare_token(tok),
                rmw.gid(tok),
            )
        t = cmd_vel_type(self.distro)
        topic = rmw.resolve(ns, CMD_VEL_TOPIC)
        tok = node.entity_token(self._eid(), rmw.SUBSCRIPTION, topic, t, self.distro, rmw.QoS())
        link.handles.append(
            self.session.declare_subscriber(
                rmw.data_key(self.domain, topic, t, self.distro), self._cmd_vel_callback(link)
            )
        )
        link.handles.append(self.session.liveliness().declare_token(tok))
        with self._lock:
            self.links[robot] = link
        _log.info(
            "%s: ROS node %s/%s on domain %d (%s)", robot, ns, NODE_NAME, self.domain, self.distro
        )
        return link

    def _cmd_vel_callback(self, link: RobotLink) -> Callable[[Any], None]:
        key = messages.key(link.robot, messages.CMD, "twist")

        def on_cmd_vel(sample: Any) -> None:  # a Zenoh callback: never blocks, never raises
            try:
                cmd = twist_command(bytes(sample.payload.to_bytes()), self.distro)
                self.session.put(
                    key,
                    cmd.encode(),
                    encoding=messages.ENCODING,
                    congestion_control=_drop(),
                )
                link.forwarded += 1
            except Exception as e:
                link.refused += 1
                if link.refused <= 3 or link.refused % 100 == 0:
                    _log.warning("%s: cmd_vel refused (%d so far): %s", link.robot, link.refused, e)

        return on_cmd_vel


def odom_planar(o: messages.Odom) -> tuple[float, rosmsg.Planar]:
    """(stamp, pose and twist) of a ``robotd.odom/1`` message (decoded, so validated)."""
    x, y, th = o.pose
    vx, vy, wz = o.twist
    return o.stamp, rosmsg.Planar(x, y, th, o.pose_cov, vx, vy, wz, o.twist_cov)


def _drop() -> Any:
    import zenoh

    return zenoh.CongestionControl.DROP
