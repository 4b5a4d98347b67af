"""Independent producer of test logs: writes genuine ROS 2 (CDR) and Foxglove (protobuf) MCAP
files with the official Python packages, so depthfill is tested against logs it did not write.

usage: make_logs.py ros2|foxglove OUT.mcap [--frames N] [--width W] [--height H]
                    [--chunk-size BYTES] [--compression zstd|lz4|none]
                    [--camera-info-once]  (ros2 only: CameraInfo with the first frame only)

Scene: a slanted plane (disparity affine in u, v) with a box obstacle (larger disparity)
covered by the mask; every pixel is valid, so after filling every pixel reprojects.
"""
import argparse
import json
import struct
import sys

SEP = "=" * 80 + "\n"
HEADER = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
TIME = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
ROI = "MSG: sensor_msgs/RegionOfInterest\nuint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n"
IMAGE_BODY = "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n"
IMAGE = IMAGE_BODY + SEP + HEADER + SEP + TIME
DISPARITY = (
    "std_msgs/Header header\nsensor_msgs/Image image\nfloat32 f\nfloat32 t\nsensor_msgs/RegionOfInterest valid_window\n"
    "float32 min_disparity\nfloat32 max_disparity\nfloat32 delta_d\n" + SEP + HEADER + SEP + TIME + SEP
    + "MSG: sensor_msgs/Image\n" + IMAGE_BODY + SEP + ROI
)
CAMERA_INFO = (
    "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\nfloat64[9] k\n"
    "float64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\nsensor_msgs/RegionOfInterest roi\n"
    + SEP + HEADER + SEP + TIME + SEP + ROI
)

FX, BASELINE = 500.0, 0.25
START = 1_700_000_000 * 10**9


def scene(w, h):
    """Row-major float32 disparity and uint8 mask."""
    disp, mask = [], []
    for v in range(h):
        for u in range(w):
            d = 20.0 + 0.05 * u + 0.1 * v
            inside = w // 4 <= u < w // 2 and h // 3 <= v < 2 * h // 3
            disp.append(d + 15.0 if inside else d)
            mask.append(255 if inside else 0)
    return disp, mask


def projection(w, h, right):
    cx, cy = (w - 1) / 2, (h - 1) / 2
    return [FX, 0, cx, -FX * BASELINE if right else 0.0, 0, FX, cy, 0, 0, 0, 1, 0]


def stamp(i):
    ns = START + i * 100_000_000
    return ns, {"sec": ns // 10**9, "nanosec": ns % 10**9}


def ros2(path, frames, w, h, chunk_size=1 << 20, compression="zstd", camera_info_once=False):
    from mcap.writer import CompressionType
    from mcap_ros2.writer import Writer

    disp, mask = scene(w, h)
    dbytes = struct.pack("<%df" % len(disp), *disp)
    with open(path, "wb") as f:
        wr = Writer(f, chunk_size=chunk_size, compression=CompressionType[compression.upper()])
        s_disp = wr.register_msgdef("stereo_msgs/msg/DisparityImage", DISPARITY)
        s_img = wr.register_msgdef("sensor_msgs/msg/Image", IMAGE)
        s_info = wr.register_msgdef("sensor_msgs/msg/CameraInfo", CAMERA_INFO)
        for i in range(frames):
            ns, st = stamp(i)
            header = {"stamp": st, "frame_id": "left_optical"}
            for topic, right in (("/cam/left/camera_info", False), ("/cam/right/camera_info", True)):
                if camera_info_once and i > 0:
                    break
                cx = (w - 1) / 2
                wr.write_message(topic, s_info, {
                    "header": header, "height": h, "width": w, "distortion_model": "plumb_bob", "d": [0.0] * 5,
                    "k": [FX, 0, cx, 0, FX, (h - 1) / 2, 0, 0, 1], "r": [1, 0, 0, 0, 1, 0, 0, 0, 1],
                    "p": projection(w, h, right), "binning_x": 0, "binning_y": 0,
                    "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
                }, log_time=ns, publish_time=ns)
            image = {"header": header, "height": h, "width": w, "encoding": "32FC1", "is_bigendian": 0, "step": 4 * w, "data": dbytes}
            wr.write_message("/cam/disparity", s_disp, {
                "header": header, "image": image, "f": FX, "t": BASELINE,
                "valid_window": {"x_offset": 0, "y_offset": 0, "height": h, "width": w, "do_rectify": False},
                "min_disparity": 0.0, "max_disparity": 128.0, "delta_d": 1 / 16,
            }, log_time=ns, publish_time=ns)
            wr.write_message("/seg/obstacle_mask", s_img, {
                "header": header, "height": h, "width": w, "encoding": "mono8", "is_bigendian": 0, "step": w, "data": bytes(mask),
            }, log_time=ns + 1000, publish_time=ns + 1000)
        wr.finish()


def foxglove(path, frames, w, h):
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    from google.protobuf.timestamp_pb2 import Timestamp
    from mcap_protobuf.writer import Writer

    disp, mask = scene(w, h)
    dbytes = struct.pack("<%df" % len(disp), *disp)
    with open(path, "wb") as f:
        wr = Writer(f)
        for i in range(frames):
            ns, _ = stamp(i)
            ts = Timestamp(seconds=ns // 10**9, nanos=ns % 10**9)
            cx = (w - 1) / 2
            for topic, right in (("/cam/left/calibration", False), ("/cam/right/calibration", True)):
                wr.write_message(topic, CameraCalibration(
                    timestamp=ts, frame_id="left_optical", width=w, height=h, distortion_model="plumb_bob",
                    D=[0.0] * 5, K=[FX, 0, cx, 0, FX, (h - 1) / 2, 0, 0, 1], R=[1, 0, 0, 0, 1, 0, 0, 0, 1],
                    P=projection(w, h, right)), log_time=ns, publish_time=ns)
            wr.write_message("/cam/disparity", RawImage(timestamp=ts, frame_id="left_optical", width=w, height=h,
                                                         encoding="32FC1", step=4 * w, data=dbytes), log_time=ns, publish_time=ns)
            wr.write_message("/cam/obstacle_mask", RawImage(timestamp=ts, frame_id="left_optical", width=w, height=h,
                                                             encoding="mono8", step=w, data=bytes(mask)), log_time=ns, publish_time=ns)
        wr.finish()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("kind", choices=["ros2", "foxglove"])
    ap.add_argument("out")
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--width", type=int, default=64)
    ap.add_argument("--height", type=int, default=48)
    ap.add_argument("--chunk-size", type=int, default=1 << 20)
    ap.add_argument("--compression", choices=["zstd", "lz4", "none"], default="zstd")
    ap.add_argument("--camera-info-once", action="store_true")
    a = ap.parse_args()
    if a.kind == "ros2":
        ros2(a.out, a.frames, a.width, a.height, a.chunk_size, a.compression, a.camera_info_once)
    else:
        foxglove(a.out, a.frames, a.width, a.height)
    json.dump({"stamps": [stamp(i)[0] for i in range(a.frames)], "pixels": a.width * a.height}, sys.stdout)


if __name__ == "__main__":
    main()
