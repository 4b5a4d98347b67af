"""Independent producer of hostile ROS 2 logs (mcap-ros2-support), one case each, for the
pairing, calibration and message-definition tests. Same scene and rig as make_logs.py.

usage: make_hostile_logs.py CASE OUT.mcap [--frames N] [--offset-ns NS] [--late-ns NS]

cases:
  reversed      every message written in reverse file order (log times still true)
  masks-first   all masks written before all disparities
  late-masks    each mask logged --late-ns after its disparity (same header stamp)
  stamp-offset  mask header stamps --offset-ns off the disparity's
  zero-stamps   mask header stamps 0
  two-rigs      a second rig (fx 800, B 0.12) logs its camera info under /rig2; the
                disparity belongs to /rig1 (fx 500, B 0.25), by frame_id and namespace
  min-disparity DisparityImage min_disparity 25: the scene's pixels below it are invalid
  huge-values   a block of FLT_MAX and +inf disparities beside the obstacle
  compressed-mask  the mask is a sensor_msgs/msg/CompressedImage topic (PNG)
  duplicate-stamps frames 2k and 2k+1 share a header stamp (log times differ)
Prints {"stamps": [...], "pixels": N} like make_logs.py.
"""
import argparse
import json
import struct
import sys
import zlib

from make_logs import CAMERA_INFO, DISPARITY, FX, BASELINE, IMAGE, projection, scene, stamp

COMPRESSED = "std_msgs/Header header\nstring format\nuint8[] data\n" + "=" * 80 + "\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n" + "=" * 80 + "\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"


def png_grey8(w, h, pixels):
    """An 8-bit grey PNG, written by hand (zlib and struct only)."""
    raw = b"".join(b"\x00" + bytes(pixels[y * w:(y + 1) * w]) for y in range(h))

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b"")


def camera_info(header, w, h, fx, baseline, right):
    cx, cy = (w - 1) / 2, (h - 1) / 2
    return {
        "header": header, "height": h, "width": w, "distortion_model": "plumb_bob", "d": [0.0] * 5,
        "k": [fx, 0, cx, 0, fx, cy, 0, 0, 1], "r": [1, 0, 0, 0, 1, 0, 0, 0, 1],
        "p": [fx, 0, cx, -fx * baseline if right else 0.0, 0, fx, cy, 0, 0, 0, 1, 0],
        "binning_x": 0, "binning_y": 0,
        "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("case")
    ap.add_argument("out")
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--width", type=int, default=64)
    ap.add_argument("--height", type=int, default=48)
    ap.add_argument("--offset-ns", type=int, default=20_000_000)
    ap.add_argument("--late-ns", type=int, default=1_500_000_000)
    a = ap.parse_args()
    w, h, case = a.width, a.height, a.case

    from mcap_ros2.writer import Writer

    disp, mask = scene(w, h)
    min_disparity = 0.0
    if case == "min-disparity":
        min_disparity = 25.0
    if case == "huge-values":
        for v in range(h // 3, 2 * h // 3):
            for u in range(w // 2, w // 2 + 4):
                disp[v * w + u] = 3.4028235e38 if u % 2 else float("inf")
    dbytes = struct.pack("<%df" % len(disp), *disp)

    # (log_time, topic, schema key, message); sorted, then reordered per case.
    msgs = []
    for i in range(a.frames):
        ns, st = stamp(i)
        if case == "duplicate-stamps":
            st = stamp(i // 2)[1]
        rig = "/rig1" if case == "two-rigs" else "/cam"
        frame_id = "rig1_left" if case == "two-rigs" else "left_optical"
        header = {"stamp": st, "frame_id": frame_id}
        for side, right in (("left", False), ("right", True)):
            msgs.append((ns, f"{rig}/{side}/camera_info", "info", camera_info(header, w, h, FX, BASELINE, right)))
            if case == "two-rigs":
                h2 = {"stamp": st, "frame_id": f"rig2_{side}"}
                msgs.append((ns, f"/rig2/{side}/camera_info", "info", camera_info(h2, w, h, 800.0, 0.12, right)))
        image = {"header": header, "height": h, "width": w, "encoding": "32FC1", "is_bigendian": 0, "step": 4 * w, "data": dbytes}
        msgs.append((ns, f"{rig}/disparity", "disp", {
            "header": header, "image": image, "f": FX, "t": BASELINE,
            "valid_window": {"x_offset": 0, "y_offset": 0, "height": h, "width": w, "do_rectify": False},
            "min_disparity": min_disparity, "max_disparity": 128.0, "delta_d": 1 / 16,
        }))
        mns = st["sec"] * 10**9 + st["nanosec"]
        if case == "stamp-offset":
            mns = ns + a.offset_ns
        if case == "zero-stamps":
            mns = 0
        mheader = {"stamp": {"sec": mns // 10**9, "nanosec": mns % 10**9}, "frame_id": frame_id}
        mlog = ns + 1000 + (a.late_ns if case == "late-masks" else 0)
        if case == "compressed-mask":
            msgs.append((mlog, "/seg/obstacle_mask", "compressed", {"header": mheader, "format": "png", "data": png_grey8(w, h, mask)}))
        else:
            msgs.append((mlog, "/seg/obstacle_mask", "img", {
                "header": mheader, "height": h, "width": w, "encoding": "mono8", "is_bigendian": 0, "step": w, "data": bytes(mask),
            }))
    msgs.sort(key=lambda m: m[0])
    if case == "reversed":
        msgs.reverse()
    if case == "masks-first":
        msgs.sort(key=lambda m: (m[2] != "img", m[0]))

    with open(a.out, "wb") as f:
        wr = Writer(f)
        schemas = {
            "disp": wr.register_msgdef("stereo_msgs/msg/DisparityImage", DISPARITY),
            "img": wr.register_msgdef("sensor_msgs/msg/Image", IMAGE),
            "info": wr.register_msgdef("sensor_msgs/msg/CameraInfo", CAMERA_INFO),
            "compressed": wr.register_msgdef("sensor_msgs/msg/CompressedImage", COMPRESSED),
        }
        for log_time, topic, key, m in msgs:
            wr.write_message(topic, schemas[key], m, log_time=log_time, publish_time=log_time)
        wr.finish()
    json.dump({"stamps": [stamp(i)[0] for i in range(a.frames)], "pixels": w * h}, sys.stdout)


if __name__ == "__main__":
    main()
