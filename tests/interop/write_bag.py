"""Writes a small ROS 2 bag with the official Python MCAP stack, as a robot would
record one: standard message types, topic names of its own choosing, joint
states at a higher rate than the camera, and joint names in another order.

Usage: python3 write_bag.py OUT.mcap [--repeat-stamp K] [--episodes N]
(--repeat-stamp K: frame K+1 carries frame K's stamp, as a camera driver that
repeats a stamp writes it. --episodes N: N episodes one after another in the
bag, 2 s apart, each announced by a std_msgs/String on /episode_start; episodes
0 and 2 get a goal [ep / 10, -0.2] on /goal as std_msgs/Float64MultiArray just
before they start, episode 1 none.)
"""

import argparse
import struct
import zlib

from mcap_ros2.writer import Writer

HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"
TIME = "int32 sec\nuint32 nanosec\n"
SEP = "=" * 80 + "\n"


def msgdef(main, deps):
    return main + "".join(f"{SEP}MSG: {name}\n{text}" for name, text in deps)


JOINT_STATE = msgdef(
    "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n",
    [("std_msgs/Header", HEADER), ("builtin_interfaces/Time", TIME)],
)
COMPRESSED = msgdef(
    "std_msgs/Header header\nstring format\nuint8[] data\n",
    [("std_msgs/Header", HEADER), ("builtin_interfaces/Time", TIME)],
)
CAMERA_INFO = msgdef(
    "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\n"
    "float64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\n"
    "sensor_msgs/RegionOfInterest roi\n",
    [
        ("std_msgs/Header", HEADER),
        ("builtin_interfaces/Time", TIME),
        ("sensor_msgs/RegionOfInterest",
         "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n"),
    ],
)


def png(width, height, value):
    """A minimal grey RGB PNG."""
    raw = b"".join(b"\x00" + bytes([value, value, value]) * width for _ in range(height))

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


def stamp(ns):
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


STRING = "string data\n"
FLOAT64_MULTI_ARRAY = msgdef(
    "std_msgs/MultiArrayLayout layout\nfloat64[] data\n",
    [("std_msgs/MultiArrayLayout", "std_msgs/MultiArrayDimension[] dim\nuint32 data_offset\n"),
     ("std_msgs/MultiArrayDimension", "string label\nuint32 size\nuint32 stride\n")],
)
FLOAT64_MULTI_ARRAY = msgdef(
    "std_msgs/MultiArrayLayout layout\nfloat64[] data\n",
    [("std_msgs/MultiArrayLayout", "std_msgs/MultiArrayDimension[] dim\nuint32 data_offset\n"),
     ("std_msgs/MultiArrayDimension", "string label\nuint32 size\nuint32 stride\n")],
)


def main(out, repeat_stamp=None, episodes=1):
    with open(out, "wb") as f:
        w = Writer(f)
        for ep in range(episodes):
            write_episode(w, ep, 1_700_000_000_000_000_000 + ep * 3_200_000_000, repeat_stamp, episodes > 1)
        w.finish()


def write_episode(w, ep, t0, repeat_stamp, marked):
    frames = 12
    frame_dt = 100_000_000  # 10 Hz camera
    joint_dt = 20_000_000  # 50 Hz joints
    names = ["shoulder", "elbow", "wrist"]
    js = w.register_msgdef("sensor_msgs/msg/JointState", JOINT_STATE)
    img = w.register_msgdef("sensor_msgs/msg/CompressedImage", COMPRESSED)
    info = w.register_msgdef("sensor_msgs/msg/CameraInfo", CAMERA_INFO)
    if marked:
        start = w.register_msgdef("std_msgs/msg/String", STRING)
        w.write_message("/episode_start", start, {"data": f"episode {ep}"},
                        log_time=t0 - 1_000_000, publish_time=t0 - 1_000_000, sequence=ep)
        if ep != 1:
            goal = w.register_msgdef("std_msgs/msg/Float64MultiArray", FLOAT64_MULTI_ARRAY)
            w.write_message("/goal", goal, {
                "layout": {"dim": [{"label": "xy", "size": 2, "stride": 2}], "data_offset": 0},
                "data": [ep / 10, -0.2],
            }, log_time=t0 - 2_000_000, publish_time=t0 - 2_000_000, sequence=ep)
    for i in range(frames * 5):
        t = t0 + i * joint_dt
        q = [0.01 * i + ep, -0.02 * i, 0.5]
        w.write_message("/robot/joint_states", js, {
            "header": {"stamp": stamp(t), "frame_id": "base"},
            "name": names, "position": q, "velocity": [], "effort": [],
        }, log_time=t, publish_time=t, sequence=i)
        # Commands list the joints in another order.
        w.write_message("/robot/joint_commands", js, {
            "header": {"stamp": stamp(t), "frame_id": "base"},
            "name": ["wrist", "shoulder", "elbow"], "position": [0.5, 0.01 * i + ep + 0.005, -0.02 * i],
            "velocity": [], "effort": [],
        }, log_time=t, publish_time=t, sequence=i)
    for k in range(frames):
        t = t0 + (k - 1 if repeat_stamp is not None and k == repeat_stamp + 1 else k) * frame_dt
        w.write_message("/cam/color/camera_info", info, {
            "header": {"stamp": stamp(t), "frame_id": "cam"},
            "height": 24, "width": 32, "distortion_model": "plumb_bob", "d": [0.0] * 5,
            "k": [40.0, 0.0, 16.0, 0.0, 40.0, 12.0, 0.0, 0.0, 1.0],
            "r": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            "p": [40.0, 0.0, 16.0, 0.0, 0.0, 40.0, 12.0, 0.0, 0.0, 0.0, 1.0, 0.0],
            "binning_x": 0, "binning_y": 0,
            "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
        }, log_time=t, publish_time=t, sequence=k)
        w.write_message("/cam/color/image/compressed", img, {
            "header": {"stamp": stamp(t), "frame_id": "cam"},
            "format": "rgb8; png compressed bgr8", "data": png(32, 24, 10 * k),
        }, log_time=t, publish_time=t, sequence=k)


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("out")
    parser.add_argument("--repeat-stamp", type=int)
    parser.add_argument("--episodes", type=int, default=1)
    args = parser.parse_args()
    main(args.out, args.repeat_stamp, args.episodes)
