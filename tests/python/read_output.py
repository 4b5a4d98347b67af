"""Independent consumer of depthfill's output MCAP: decodes every message with mcap_ros2 and
prints a JSON summary per topic (stamps, PointCloud2 fields and point counts, filled flags and
point sources, mono8 image codes, transform edges).

usage: read_output.py OUT.mcap [TRUTH.f32]

With TRUTH (the exact disparity, little-endian float32, row-major, 0 = none), each disparity
message is also compared with it: density (valid share of the pixels with truth) and MAE.
"""
import json
import math
import struct
import sys

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory


def main():
    out = {}
    truth = None
    if len(sys.argv) > 2:
        with open(sys.argv[2], "rb") as f:
            raw = f.read()
        truth = struct.unpack("<%df" % (len(raw) // 4), raw)
    with open(sys.argv[1], "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, msg in reader.iter_decoded_messages():
            t = out.setdefault(channel.topic, {"schema": schema.name, "stamps": [], "log_times": []})
            t["log_times"].append(message.log_time)
            if schema.name == "tf2_msgs/msg/TFMessage":
                for tr in msg.transforms:
                    t["stamps"].append(tr.header.stamp.sec * 10**9 + tr.header.stamp.nanosec)
                    t.setdefault("edges", []).append([tr.header.frame_id, tr.child_frame_id])
                    q = tr.transform.rotation
                    t.setdefault("quaternion_norms", []).append(math.sqrt(q.x**2 + q.y**2 + q.z**2 + q.w**2))
                continue
            t["stamps"].append(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)
            if schema.name == "sensor_msgs/msg/PointCloud2":
                t["fields"] = [(fl.name, fl.offset, fl.datatype) for fl in msg.fields]
                rgb = [fl.offset for fl in msg.fields if fl.name == "rgb"]
                if rgb:
                    cols = {bytes(msg.data[k * msg.point_step + rgb[0]:k * msg.point_step + rgb[0] + 4]) for k in range(0, msg.width, max(1, msg.width // 200))}
                    t.setdefault("distinct_rgb", []).append(len(cols))
                t.setdefault("points", []).append(msg.width * msg.height)
                step = msg.point_step
                filled = sum(msg.data[k * step + 12] for k in range(msg.width))
                t.setdefault("filled", []).append(filled)
                src = [fl.offset for fl in msg.fields if fl.name == "source"]
                if src:
                    counts = [0, 0, 0]
                    for k in range(msg.width):
                        counts[msg.data[k * step + src[0]]] += 1
                    t.setdefault("sources", []).append(counts)
                zs = [struct.unpack_from("<f", msg.data, k * step + 8)[0] for k in range(0, msg.width, max(1, msg.width // 50))]
                t.setdefault("min_z", []).append(min(zs) if zs else None)
                t.setdefault("max_z", []).append(max(zs) if zs else None)
            if schema.name == "stereo_msgs/msg/DisparityImage":
                t.setdefault("encoding", msg.image.encoding)
                t.setdefault("size", [msg.image.width, msg.image.height])
                n = msg.image.width * msg.image.height
                vals = struct.unpack_from("<%df" % n, bytes(msg.image.data))
                t.setdefault("non_finite", []).append(sum(1 for v in vals if not math.isfinite(v)))
                t.setdefault("max_disparity_value", []).append(max(vals) if vals else None)
                if truth is not None and len(truth) == n:
                    pairs = [(v, g) for v, g in zip(vals, truth) if g > 0]
                    meas = [abs(v - g) for v, g in pairs if v > 0 and math.isfinite(v)]
                    t.setdefault("density", []).append(len(meas) / max(1, len(pairs)))
                    t.setdefault("mae", []).append(sum(meas) / max(1, len(meas)))
            if schema.name == "sensor_msgs/msg/Image" and msg.encoding == "32FC1":
                n = msg.width * msg.height
                vals = struct.unpack_from("<%df" % n, bytes(msg.data))
                t.setdefault("min_value", []).append(min(vals) if vals else None)
                t.setdefault("max_value", []).append(max(vals) if vals else None)
            if schema.name == "sensor_msgs/msg/Image" and msg.encoding == "mono8":
                codes = {}
                for b in bytes(msg.data):
                    codes[b] = codes.get(b, 0) + 1
                t.setdefault("codes", []).append({str(k): v for k, v in sorted(codes.items())})
            if schema.name == "sensor_msgs/msg/CameraInfo":
                t.setdefault("p", list(msg.p))
        summary = reader.get_summary()
        compressions = sorted({ci.compression for ci in summary.chunk_indexes}) if summary else []
    json.dump({"topics": out, "chunk_compression": compressions}, sys.stdout)


if __name__ == "__main__":
    main()
