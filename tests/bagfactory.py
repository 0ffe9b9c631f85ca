"""Small real ROS 1 bags for the convert / info tests, written with rosbags' Writer.

`write_generic_bag` writes non-Ford bags with other message types (String, LaserScan, Odometry, a custom
type) in any chunk compression; `write_ford_like_bag` writes a short Ford-format bag with hand-chosen poses
(for exact frame checks) and a known host-minus-GPS clock offset.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

CUSTOM_MSGDEF = "std_msgs/Header header\nfloat64[] values\nstring label\nuint8 level\n"
CUSTOM_TYPE = "acme_msgs/msg/Reading"


def _writer(path: Path, compression: str):
    from rosbags.rosbag1 import Writer

    w = Writer(path)
    if compression != "none":
        w.set_compression(Writer.CompressionFormat[compression.upper()])
    return w


def _store():
    from rosbags.typesys import get_types_from_msg

    from toolkit.ros.typestores import ros1_typestore

    store = ros1_typestore()
    if CUSTOM_TYPE not in store.fielddefs:
        store.register(get_types_from_msg(CUSTOM_MSGDEF, CUSTOM_TYPE))
    return store


def _header(store, t_ns: int, frame: str, seq: int = 0):
    Time = store.types["builtin_interfaces/msg/Time"]
    Header = store.types["std_msgs/msg/Header"]
    return Header(seq=seq, stamp=Time(sec=t_ns // 10**9, nanosec=t_ns % 10**9), frame_id=frame)


def write_generic_bag(path: Path, compression: str = "none", n: int = 50, t0_ns: int = 1_500_000_000 * 10**9) -> dict:
    """A non-Ford bag; returns {topic: count}."""
    store = _store()
    T = store.types
    counts = {"/chatter": n, "/scan": n, "/odom": n, "/reading": n}
    with _writer(path, compression) as w:
        c_str = w.add_connection("/chatter", "std_msgs/msg/String", typestore=store)
        c_scan = w.add_connection("/scan", "sensor_msgs/msg/LaserScan", typestore=store)
        c_odom = w.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=store)
        c_rd = w.add_connection("/reading", CUSTOM_TYPE, msgdef=CUSTOM_MSGDEF, typestore=store)
        for i in range(n):
            t = t0_ns + i * 20_000_000
            w.write(
                c_str,
                t,
                store.serialize_ros1(T["std_msgs/msg/String"](data=f"hello {i}" * (i % 3)), "std_msgs/msg/String"),
            )
            scan = T["sensor_msgs/msg/LaserScan"](
                header=_header(store, t, "laser", i),
                angle_min=-1.0,
                angle_max=1.0,
                angle_increment=0.1,
                time_increment=0.0,
                scan_time=0.1,
                range_min=0.1,
                range_max=30.0,
                ranges=np.linspace(1.0, 2.0, 5 + i % 4, dtype=np.float32),
                intensities=np.zeros(0, np.float32),
            )
            w.write(c_scan, t + 1000, store.serialize_ros1(scan, "sensor_msgs/msg/LaserScan"))
            P = T["geometry_msgs/msg/Point"]
            Q = T["geometry_msgs/msg/Quaternion"]
            V = T["geometry_msgs/msg/Vector3"]
            odom = T["nav_msgs/msg/Odometry"](
                header=_header(store, t, "odom", i),
                child_frame_id="base_link",
                pose=T["geometry_msgs/msg/PoseWithCovariance"](
                    pose=T["geometry_msgs/msg/Pose"](
                        position=P(x=i, y=2.0 * i, z=0.5), orientation=Q(x=0, y=0, z=0, w=1)
                    ),
                    covariance=np.arange(36, dtype=np.float64),
                ),
                twist=T["geometry_msgs/msg/TwistWithCovariance"](
                    twist=T["geometry_msgs/msg/Twist"](linear=V(x=1.0, y=0, z=0), angular=V(x=0, y=0, z=0.1)),
                    covariance=np.zeros(36),
                ),
            )
            w.write(c_odom, t + 2000, store.serialize_ros1(odom, "nav_msgs/msg/Odometry"))
            rd = T[CUSTOM_TYPE](
                header=_header(store, t, "sensor", i),
                values=np.arange(i % 5, dtype=np.float64),
                label="x" * (i % 7),
                level=i % 256,
            )
            w.write(c_rd, t + 3000, store.serialize_ros1(rd, CUSTOM_TYPE))
    return counts


def quat_from_rpy(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """ZYX Euler to (x, y, z, w), written out by hand (independent of toolkit.geometry)."""
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    return (
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
        cr * cp * cy + sr * sp * sy,
    )


def write_ford_like_bag(
    path: Path,
    host_minus_gps_ns: int,
    gps_t0_ns: int = 1_500_900_000 * 10**9,
    n: int = 40,
    compression: str = "none",
    with_gps_time: bool = True,
    extra_generic: bool = False,
    big_tf: int = 0,
) -> dict:
    """A short Ford-format bag at 100 Hz; pose i has NED position (i, 2i, -3) and yaw/pitch/roll from i.
    big_tf: one more /tf message first, of that many transforms body -> part_k at NED (k, 0, 0)."""
    store = _store()
    T = store.types
    P, Q, V = T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Quaternion"], T["geometry_msgs/msg/Vector3"]
    counts = {}
    with _writer(path, compression) as w:
        conns = {
            "/pose_ground_truth": w.add_connection(
                "/pose_ground_truth", "geometry_msgs/msg/PoseStamped", typestore=store
            ),
            "/pose_raw": w.add_connection("/pose_raw", "geometry_msgs/msg/PoseStamped", typestore=store),
            "/tf": w.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=store),
            "/velocity_raw": w.add_connection("/velocity_raw", "geometry_msgs/msg/Vector3Stamped", typestore=store),
            "/imu": w.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=store),
            "/gps": w.add_connection("/gps", "sensor_msgs/msg/NavSatFix", typestore=store),
        }
        if with_gps_time:
            conns["/gps_time"] = w.add_connection("/gps_time", "sensor_msgs/msg/TimeReference", typestore=store)
        if extra_generic:
            conns["/chatter"] = w.add_connection("/chatter", "std_msgs/msg/String", typestore=store)
            conns["/image_front_left"] = w.add_connection("/image_front_left", "sensor_msgs/msg/Image", typestore=store)
        counts = dict.fromkeys(conns, 0)

        def put(topic, t, msg, typ):
            w.write(conns[topic], t, store.serialize_ros1(msg, typ))
            counts[topic] += 1

        if big_tf:
            parts = [
                T["geometry_msgs/msg/TransformStamped"](
                    header=_header(store, gps_t0_ns + host_minus_gps_ns, "body", 0),
                    child_frame_id=f"part_{k}",
                    transform=T["geometry_msgs/msg/Transform"](
                        translation=V(x=float(k), y=0.0, z=0.0), rotation=Q(0.0, 0.0, 0.0, 1.0)
                    ),
                )
                for k in range(big_tf)
            ]
            put(
                "/tf",
                gps_t0_ns + host_minus_gps_ns,
                T["tf2_msgs/msg/TFMessage"](transforms=parts),
                "tf2_msgs/msg/TFMessage",
            )
        for i in range(n):
            gps = gps_t0_ns + i * 10_000_000
            host = gps + host_minus_gps_ns
            q = Q(*quat_from_rpy(0.01 * i, -0.02 * i, 0.1 * i))
            pose = T["geometry_msgs/msg/Pose"](position=P(x=float(i), y=2.0 * i, z=-3.0), orientation=q)
            for topic in ("/pose_ground_truth", "/pose_raw"):
                put(
                    topic,
                    host + 100,
                    T["geometry_msgs/msg/PoseStamped"](header=_header(store, host, "map", i), pose=pose),
                    "geometry_msgs/msg/PoseStamped",
                )
            tr = T["geometry_msgs/msg/TransformStamped"](
                header=_header(store, host, "map", i),
                child_frame_id="body",
                transform=T["geometry_msgs/msg/Transform"](translation=V(x=float(i), y=2.0 * i, z=-3.0), rotation=q),
            )
            put("/tf", host + 200, T["tf2_msgs/msg/TFMessage"](transforms=[tr]), "tf2_msgs/msg/TFMessage")
            put(
                "/velocity_raw",
                host + 300,
                T["geometry_msgs/msg/Vector3Stamped"](
                    header=_header(store, host, "body", i), vector=V(x=10.0, y=0.5, z=-0.1)
                ),
                "geometry_msgs/msg/Vector3Stamped",
            )
            imu = T["sensor_msgs/msg/Imu"](
                header=_header(store, host, "body", i),
                orientation=q,
                orientation_covariance=np.diag([0.01, 0.02, 0.03]).ravel(),
                angular_velocity=V(x=0.1, y=0.2, z=0.3),
                angular_velocity_covariance=np.arange(9, dtype=np.float64),
                linear_acceleration=V(x=1.0, y=2.0, z=-9.8),
                linear_acceleration_covariance=np.diag([1.0, 2.0, 3.0]).ravel(),
            )
            put("/imu", host + 400, imu, "sensor_msgs/msg/Imu")
            fix = T["sensor_msgs/msg/NavSatFix"](
                header=_header(store, host, "body", i),
                status=T["sensor_msgs/msg/NavSatStatus"](status=0, service=1),
                latitude=42.29 + i * 1e-6,
                longitude=-83.22,
                altitude=200.0,
                position_covariance=np.eye(3).ravel(),
                position_covariance_type=2,
            )
            put("/gps", host + 500, fix, "sensor_msgs/msg/NavSatFix")
            if with_gps_time:
                tref = T["sensor_msgs/msg/TimeReference"](
                    header=_header(store, host, "", i),
                    time_ref=T["builtin_interfaces/msg/Time"](sec=gps // 10**9, nanosec=gps % 10**9),
                    source="gps",
                )
                put("/gps_time", host + 600, tref, "sensor_msgs/msg/TimeReference")
            if extra_generic:
                put("/chatter", host + 700, T["std_msgs/msg/String"](data=f"m{i}"), "std_msgs/msg/String")
                if i % 10 == 0:  # a large message (converted one by one): 640 x 200 RGB
                    img = T["sensor_msgs/msg/Image"](
                        header=_header(store, host, "camera", i),
                        height=200,
                        width=640,
                        encoding="rgb8",
                        is_bigendian=0,
                        step=1920,
                        data=np.full(200 * 1920, i % 256, dtype=np.uint8),
                    )
                    put("/image_front_left", host + 800, img, "sensor_msgs/msg/Image")
    return counts


def synth_mcap(folder: Path, duration_s: float, seed: int) -> tuple[list[Path], Path]:
    """A synthetic two-vehicle drive as Ford bags (toolkit synth) and their converted MCAP (toolkit convert)."""
    from toolkit.ford.convert import ConvertOptions, convert
    from toolkit.ford.synth import write_ford_bags

    bags = sorted(write_ford_bags(folder / "bags", duration_s=duration_s, seed=seed).bags.values())
    mcap = folder / "both.mcap"
    convert(bags, mcap, ConvertOptions())
    return bags, mcap


def synth_lidar_mcap(folder: Path, duration_s: float, seed: int, lidar: tuple[str, ...]) -> Path:
    """A synthetic drive with the given roof LiDARs (toolkit synth --lidar), converted with its point clouds and
    /tf_static (toolkit convert); the extrinsics files stay beside the bags."""
    from toolkit.ford.convert import ConvertOptions, convert
    from toolkit.ford.synth import write_ford_bags

    bags = sorted(write_ford_bags(folder / "bags", duration_s=duration_s, seed=seed, lidar=lidar).bags.values())
    mcap = folder / "lidar.mcap"
    convert(bags, mcap, ConvertOptions())
    return mcap


def shared_lidar_mcap(tmp_path_factory, duration_s: float, seed: int, lidar: tuple[str, ...]) -> Path:
    """synth_lidar_mcap made once per test session for each (duration, seed, sensors), under the session's base
    temporary folder, so test modules asking for the same drive share it (the LiDAR drive costs a minute)."""
    folder = tmp_path_factory.getbasetemp() / f"shared-lidar-{duration_s:g}s-seed{seed}-{'-'.join(lidar)}"
    mcap = folder / "lidar.mcap"
    if not mcap.is_file():
        folder.mkdir(parents=True, exist_ok=True)
        synth_lidar_mcap(folder, duration_s, seed, lidar)
    return mcap


def rewrite_mcap(src: Path, dst: Path, keep=lambda topic: True, edit=None, until_s: float | None = None) -> Path:
    """A copy of the MCAP `src` in `dst` (the tests' damaged and trimmed inputs): the topics `keep(topic)` keeps,
    the first `until_s` seconds when given, messages through `edit(topic, index in its topic, data) -> data` when
    given; schemas, channels and metadata as they are."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(src, "rb") as fin, open(dst, "wb") as fout:
        reader = make_reader(fin)
        end = None if until_s is None else reader.get_summary().statistics.message_start_time + int(until_s * 1e9)
        w = Writer(fout)
        w.start("ros2", "test")
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        seen: dict[str, int] = {}
        for schema, channel, message in reader.iter_messages(ending_before=end):
            if not keep(channel.topic):
                continue
            if schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = w.register_channel(
                    channel.topic, channel.message_encoding, schemas[schema.id], channel.metadata
                )
            k = seen.get(channel.topic, 0)
            seen[channel.topic] = k + 1
            data = message.data if edit is None else edit(channel.topic, k, message.data)
            w.add_message(channels[channel.id], message.log_time, data, message.publish_time)
        for m in reader.iter_metadata():
            w.add_metadata(m.name, m.metadata)
        w.finish()
    return dst
