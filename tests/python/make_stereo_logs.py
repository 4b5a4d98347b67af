"""Independent producer of ROS 2 logs that carry camera images and CameraInfo only (no
disparity), written with mcap-ros2-support, for the stereo matching tests.

usage: make_stereo_logs.py CASE OUT.mcap [--frames N] [--width W] [--height H]
                           [--truth OUT.f32] [--pngs DIR]

Scene: a textured fronto-parallel background at disparity 12 px and a textured box in front
of it at disparity 24 px (left-image columns w/3..2w/3, rows h/4..3h/4); the right image is
the left one seen from a camera shifted along x, so the exact left disparity is known. With
--truth the exact left disparity is written as little-endian float32, row-major (0 where the
right camera cannot see the point: the band left of the box and the left border).

cases:
  raw        mono8 sensor_msgs/msg/Image topics
  png        rgb8 pairs as PNG sensor_msgs/msg/CompressedImage
  jpeg       rgb8 pairs as JPEG (quality 95) sensor_msgs/msg/CompressedImage
  bad        raw mono8 left images, PNG right images, each frame broken a way of its own:
             1: the right image is 8 px narrower; 2: the right image is 40 ms late;
             3: the left image is encoded "yuv422"; 4: the right image is a truncated PNG;
             5: the right image is a corrupt JPEG; 0 and 6+: good
  foxglove   Foxglove protobuf (mcap-protobuf-support): foxglove.CompressedImage PNG left
             images, foxglove.RawImage rgb8 right images, foxglove.CameraCalibration
  no-right-info   raw, and only the left CameraInfo
  unrectified     raw, and CameraInfo with distortion D != 0
Prints {"stamps": [...], "width": W, "height": H}.
"""
import argparse
import json
import sys

import cv2
import numpy as np

from make_logs import CAMERA_INFO, FX, BASELINE, IMAGE, SEP, HEADER, TIME, stamp

COMPRESSED = "std_msgs/Header header\nstring format\nuint8[] data\n" + SEP + HEADER + SEP + TIME
D_BACK, D_BOX = 12, 24


def texture(h, w, seed):
    """Blob texture with detail at several scales (what a matcher locks on to)."""
    rng = np.random.default_rng(seed)
    t = np.zeros((h, w), np.float32)
    for scale, amp in ((1, 40.0), (3, 50.0), (9, 60.0)):
        small = rng.random((h // scale + 2, w // scale + 2)).astype(np.float32)
        t += amp * cv2.resize(small, (w + 2 * scale, h + 2 * scale), interpolation=cv2.INTER_LINEAR)[:h, :w]
    return np.clip(t, 0, 255)


def pair(w, h):
    """Left and right grey images and the exact left disparity."""
    pad = D_BOX + 4
    back = texture(h, w + 2 * pad, 1)
    box = texture(h, w + 2 * pad, 2) * 0.8 + 30
    x0, x1, y0, y1 = w // 3, 2 * w // 3, h // 4, 3 * h // 4
    xs = np.arange(w)
    left = back[:, pad + xs - 0].copy()
    left[y0:y1, x0:x1] = box[y0:y1, pad + x0:pad + x1]
    # The right camera sees the point at left column x in column x - d.
    right = back[:, pad + xs + D_BACK].copy()
    for xr in range(w):
        xl = xr + D_BOX
        if x0 <= xl < x1:
            right[y0:y1, xr] = box[y0:y1, pad + xl]
    truth = np.full((h, w), float(D_BACK), np.float32)
    truth[y0:y1, x0:x1] = D_BOX
    truth[y0:y1, max(0, x0 - (D_BOX - D_BACK)):x0] = 0.0  # occluded in the right image
    truth[:, :D_BACK] = 0.0  # beyond the right image's left border
    return left.astype(np.uint8), right.astype(np.uint8), truth


def camera_info(header, w, h, right, distortion=0.0):
    cx, cy = (w - 1) / 2, (h - 1) / 2
    return {
        "header": header, "height": h, "width": w, "distortion_model": "plumb_bob",
        "d": [distortion, 0.0, 0.0, 0.0, 0.0],
        "k": [FX, 0, cx, 0, FX, cy, 0, 0, 1], "r": [1, 0, 0, 0, 1, 0, 0, 0, 1],
        "p": [FX, 0, cx, -FX * BASELINE if right else 0.0, 0, FX, cy, 0, 0, 0, 1, 0],
        "binning_x": 0, "binning_y": 0,
        "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
    }


def raw(header, img, encoding="mono8"):
    h, w = img.shape[:2]
    ch = 1 if img.ndim == 2 else img.shape[2]
    return {"header": header, "height": h, "width": w, "encoding": encoding, "is_bigendian": 0,
            "step": w * ch, "data": img.tobytes()}


def compressed(header, img, fmt):
    ok, buf = cv2.imencode("." + fmt, img, [cv2.IMWRITE_JPEG_QUALITY, 95] if fmt == "jpg" else [])
    assert ok
    return {"header": header, "format": "jpeg" if fmt == "jpg" else "png", "data": buf.tobytes()}


def foxglove(path, frames, left_bgr, right_bgr, stamps):
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    from google.protobuf.timestamp_pb2 import Timestamp
    from mcap_protobuf.writer import Writer

    h, w = left_bgr.shape[:2]
    ok, png = cv2.imencode(".png", left_bgr)
    assert ok
    right_rgb = cv2.cvtColor(right_bgr, cv2.COLOR_BGR2RGB)
    with open(path, "wb") as f:
        wr = Writer(f)
        for i in range(frames):
            ns, _ = stamp(i)
            stamps.append(ns)
            ts = Timestamp(seconds=ns // 10**9, nanos=ns % 10**9)
            cx, cy = (w - 1) / 2, (h - 1) / 2
            for topic, right in (("/cam/left/calibration", False), ("/cam/right/calibration", True)):
                wr.write_message(topic, CameraCalibration(
                    timestamp=ts, frame_id="left_optical", width=w, height=h, distortion_model="plumb_bob",
                    D=[0.0] * 5, K=[FX, 0, cx, 0, FX, cy, 0, 0, 1], R=[1, 0, 0, 0, 1, 0, 0, 0, 1],
                    P=[FX, 0, cx, -FX * BASELINE if right else 0.0, 0, FX, cy, 0, 0, 0, 1, 0]), log_time=ns, publish_time=ns)
            wr.write_message("/cam/left/image_rect/compressed", CompressedImage(
                timestamp=ts, frame_id="left_optical", format="png", data=png.tobytes()), log_time=ns + 100, publish_time=ns + 100)
            wr.write_message("/cam/right/image_rect", RawImage(
                timestamp=ts, frame_id="right_optical", width=w, height=h, encoding="rgb8", step=3 * w,
                data=right_rgb.tobytes()), log_time=ns + 200, publish_time=ns + 200)
        wr.finish()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("case")
    ap.add_argument("out")
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--height", type=int, default=96)
    ap.add_argument("--truth")
    ap.add_argument("--pngs", help="also write the pair as left.png and right.png here")
    a = ap.parse_args()
    w, h, case = a.width, a.height, a.case
    from mcap_ros2.writer import Writer

    left, right, truth = pair(w, h)
    if a.truth:
        truth.astype("<f4").tofile(a.truth)
    if a.pngs:
        cv2.imwrite(a.pngs + "/left.png", left)
        cv2.imwrite(a.pngs + "/right.png", right)
    # Colour versions (BGR for OpenCV's encoder): the grey pair tinted, same luma order.
    left_c = cv2.merge([left, np.clip(left * 0.9 + 10, 0, 255).astype(np.uint8), left])
    right_c = cv2.merge([right, np.clip(right * 0.9 + 10, 0, 255).astype(np.uint8), right])
    stamps = []
    if case == "foxglove":
        foxglove(a.out, a.frames, left_c, right_c, stamps)
        json.dump({"stamps": stamps, "width": w, "height": h}, sys.stdout)
        return
    with open(a.out, "wb") as f:
        wr = Writer(f)
        sch = {
            "img": wr.register_msgdef("sensor_msgs/msg/Image", IMAGE),
            "cmp": wr.register_msgdef("sensor_msgs/msg/CompressedImage", COMPRESSED),
            "info": wr.register_msgdef("sensor_msgs/msg/CameraInfo", CAMERA_INFO),
        }
        for i in range(a.frames):
            ns, st = stamp(i)
            stamps.append(ns)
            header = {"stamp": st, "frame_id": "left_optical"}
            dist = 0.1 if case == "unrectified" else 0.0
            wr.write_message("/cam/left/camera_info", sch["info"], camera_info(header, w, h, False, dist), log_time=ns, publish_time=ns)
            if case != "no-right-info":
                rh = {"stamp": st, "frame_id": "right_optical"}
                wr.write_message("/cam/right/camera_info", sch["info"], camera_info(rh, w, h, True, dist), log_time=ns, publish_time=ns)
            lmsg, rmsg = ("img", raw(header, left)), ("img", raw(header, right))
            if case == "png":
                lmsg, rmsg = ("cmp", compressed(header, left_c, "png")), ("cmp", compressed(header, right_c, "png"))
            if case == "jpeg":
                lmsg, rmsg = ("cmp", compressed(header, left_c, "jpg")), ("cmp", compressed(header, right_c, "jpg"))
            if case == "bad":
                rmsg = ("cmp", compressed(header, right, "png"))
                if i == 1:
                    rmsg = ("cmp", compressed(header, right[:, 8:].copy(), "png"))
                if i == 2:
                    late = ns + 40_000_000
                    lh = {"stamp": {"sec": late // 10**9, "nanosec": late % 10**9}, "frame_id": "right_optical"}
                    rmsg = ("cmp", compressed(lh, right, "png"))
                if i == 3:
                    lmsg = ("img", dict(raw(header, left), encoding="yuv422"))
                if i == 4:
                    c = rmsg[1]
                    rmsg = ("cmp", dict(c, data=c["data"][: len(c["data"]) // 2]))
                if i == 5:
                    c = compressed(header, right, "jpg")
                    rmsg = ("cmp", dict(c, data=c["data"][:20] + bytes(200)))
            ltopic = "/cam/left/image_rect" + ("/compressed" if lmsg[0] == "cmp" else "")
            rtopic = "/cam/right/image_rect" + ("/compressed" if rmsg[0] == "cmp" else "")
            wr.write_message(ltopic, sch[lmsg[0]], lmsg[1], log_time=ns + 100, publish_time=ns + 100)
            wr.write_message(rtopic, sch[rmsg[0]], rmsg[1], log_time=ns + 200, publish_time=ns + 200)
        wr.finish()
    json.dump({"stamps": stamps, "width": w, "height": h}, sys.stdout)


if __name__ == "__main__":
    main()
