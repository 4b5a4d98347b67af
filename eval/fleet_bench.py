"""Fleet figures for RESULTS.md: `depthfill plan` time on a big log, peak memory of one unit
against unit length and log size, and Ray throughput with 2 workers against 1 with the
engine's per-unit overhead, on object storage (moto's S3 server on loopback).

usage: python eval/fleet_bench.py --depthfill target/release/depthfill --out eval/fleet
                                  [--work DIR] [--big-gb 2.3] [--units 8]
Needs the test packages (tests/python/requirements.txt). Writes OUT/results.json and
OUT/results.md. The big log is synthesised once into --work and kept there.
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def sh(cmd, env=None, check=True):
    p = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, env=env)
    if check and p.returncode != 0:
        sys.exit(f"{cmd} failed ({p.returncode}):\n{p.stderr[-3000:]}")
    return p


def synth(dfill, out, frames, width, height, seed=0):
    if not out.exists():
        sh([dfill, "synth", "--out", out, "--frames", frames, "--width", width, "--height", height,
            "--motion", "varied", "--seed", seed])
    return out


def units_of(manifest):
    return [json.loads(l) for l in Path(manifest).read_text().splitlines() if l.strip()]


def plan_timing(dfill, work, big_gb, py):
    # 2048×1024 frames are about 10 MB each in the log.
    big = work / "big.mcap"
    frames = 20
    if not big.exists():
        probe = synth(dfill, work / "probe.mcap", frames, 2048, 1024, 1)
        per_frame = probe.stat().st_size / frames
        n = int(big_gb * 1e9 / per_frame) + 1
        t = time.time()
        synth(dfill, big, n, 2048, 1024, 2)
        print(f"synthesised {big} ({big.stat().st_size / 1e9:.2f} GB) in {time.time() - t:.0f} s", flush=True)
    small = synth(dfill, work / "small.mcap", 20, 2048, 1024, 3)
    out = {}
    for name, log in (("big", big), ("small", small)):
        times = []
        for _ in range(5):
            # A cold page cache is not what is timed: the plan's own reads are.
            t = time.perf_counter()
            sh([dfill, "plan", log, "--outputs", work / "plan-out", "--window", "5", "--dry-run"])
            times.append(time.perf_counter() - t)
        p = sh([dfill, "plan", log, "--outputs", work / "plan-out", "--window", "5", "--dry-run"])
        out[name] = {
            "log_bytes": log.stat().st_size,
            "units": len([l for l in p.stdout.splitlines() if l.strip()]),
            "plan_seconds_median": statistics.median(times),
            "plan_seconds_max": max(times),
        }
    # The same log in object storage: the plan reads its footer and summary with range requests.
    s3 = S3Server(py)
    try:
        # moto's own cost of one ranged GET on this object (it copies the object per request).
        s3.tool("put", "fleet", "logs/big.mcap", big)
        probe = sh([s3.py, "-c", "import boto3, os, time\n"
                    "c = boto3.client('s3', endpoint_url=os.environ['S3_DIRECT'], aws_access_key_id='test',"
                    " aws_secret_access_key='test', region_name='us-east-1')\n"
                    "t = time.perf_counter()\n"
                    "c.get_object(Bucket='fleet', Key='logs/big.mcap', Range='bytes=0-1023')['Body'].read()\n"
                    "print(time.perf_counter() - t)"], env=dict(os.environ, S3_DIRECT=s3.direct))
        times = []
        s3.tool("fault", "none")
        for _ in range(5):
            t = time.perf_counter()
            p = sh([dfill, "plan", "s3://fleet/logs/big.mcap", "--outputs", "s3://fleet/plan-out/", "--window", "5",
                    "--dry-run"], env=s3.env(proxy=True))
            times.append(time.perf_counter() - t)
        seen = json.loads(s3.tool("fault", "none"))
        out["big_s3"] = {
            "log_bytes": big.stat().st_size,
            "units": len([l for l in p.stdout.splitlines() if l.strip()]),
            "plan_seconds_median": statistics.median(times),
            "plan_seconds_max": max(times),
            "requests_per_plan": seen["requests"] / 5,
            "bytes_per_plan": seen["bytes"] / 5,
            "moto_seconds_per_ranged_get": float(probe.stdout.strip()),
        }
        # Many small logs: summaries read one at a time against 16 at once.
        small_logs = [synth(dfill, work / f"many{i}.mcap", 4, 320, 160, 100 + i) for i in range(40)]
        for i, log in enumerate(small_logs):
            s3.tool("put", "fleet", f"many/log{i:02}.mcap", log)
        for readers in (1, 16):
            times = []
            for _ in range(3):
                t = time.perf_counter()
                sh([dfill, "plan", "s3://fleet/many/", "--outputs", "s3://fleet/plan-out/", "--readers", readers,
                    "--dry-run"], env=s3.env())
                times.append(time.perf_counter() - t)
            out[f"s3_40_logs_readers_{readers}"] = {
                "log_bytes": sum(l.stat().st_size for l in small_logs),
                "units": 40,
                "plan_seconds_median": statistics.median(times),
                "plan_seconds_max": max(times),
            }
    finally:
        s3.close()
    return out


def unit_memory(dfill, work):
    """Peak RSS of one unit (1242×375, GAN, fusion on, adaptive meshes): every 1 s unit of a
    40-frame and of a 200-frame log against one unit that is the whole 200-frame log. A unit's
    peak follows its worst frame (the largest hole the GAN fills), so the 1 s units are
    summed up by their maximum."""
    short_log = synth(dfill, work / "mem_short.mcap", 40, 1242, 375, 4)
    long_log = synth(dfill, work / "mem_long.mcap", 200, 1242, 375, 4)
    res = {}
    for name, log, window in (("log40_units1s", short_log, "1"), ("log200_units1s", long_log, "1"),
                              ("log200_unit20s", long_log, "100")):
        m = work / f"mem_{name}.jsonl"
        sh([dfill, "plan", log, "--outputs", work / f"mem_out_{name}", "--window", window, "--out", m])
        peaks, frames = [], 0
        for i, u in enumerate(units_of(m)):
            sh([dfill, "run", "--manifest", m, "--index", i, "--force"])
            s = json.loads(Path(u["outputs"]["summary"]).read_text())
            peaks.append(s["run"]["peak_rss_mib"])
            frames = max(frames, s["run"]["frames_written"])
        res[name] = {"units": len(peaks), "frames_per_unit": frames, "peak_rss_mib_max": max(peaks),
                     "peak_rss_mib_median": statistics.median(peaks), "log_bytes": log.stat().st_size}
    return res


class S3Server:
    def __init__(self, py):
        self.p = subprocess.Popen([py, ROOT / "tests/python/s3.py", "serve"], stdin=subprocess.PIPE,
                                  stdout=subprocess.PIPE, text=True)
        v = json.loads(self.p.stdout.readline())
        self.endpoint, self.direct, self.py = v["endpoint"], v["direct"], py
        self.tool("mkbucket", "fleet")

    def tool(self, *args):
        env = dict(os.environ, S3_DIRECT=self.direct, S3_PROXY=self.endpoint)
        return sh([self.py, ROOT / "tests/python/s3.py", *args], env=env).stdout

    def env(self, proxy=False):
        return dict(os.environ, AWS_ACCESS_KEY_ID="test", AWS_SECRET_ACCESS_KEY="test",
                    AWS_REGION="us-east-1", AWS_ENDPOINT_URL=self.endpoint if proxy else self.direct)

    def close(self):
        self.p.stdin.close()
        self.p.wait(timeout=30)


def ray_throughput(dfill, work, py, n_units):
    s3 = S3Server(py)
    try:
        logs = []
        for i in range(2):
            log = synth(dfill, work / f"ray{i}.mcap", 10 * n_units // 2, 640, 320, 30 + i)
            s3.tool("put", "fleet", f"logs/ray{i}.mcap", log)
            logs.append(log)
        res = {}
        for workers in (1, 2):
            prefix = f"s3://fleet/out-w{workers}/"
            manifest = work / f"ray_w{workers}.jsonl"
            sh([dfill, "plan", "s3://fleet/logs/", "--outputs", prefix, "--window", "1", "--out", manifest,
                "--", "--mesh", "adaptive"], env=s3.env())
            us = units_of(manifest)
            rep = work / f"ray_w{workers}.json"
            sh([py, ROOT / "examples/fleet/ray_driver.py", "--manifest", manifest, "--workers", workers,
                "--depthfill", dfill, "--threads", "1", "--json", rep], env=s3.env())
            r = json.loads(rep.read_text())
            summaries = []
            for u in us:
                key = u["outputs"]["summary"][len("s3://fleet/"):]
                local = work / "summary.json"
                s3.tool("get", "fleet", key, local)
                summaries.append(json.loads(local.read_text()))
            unit_s = sum(s["unit_seconds"] for s in summaries)
            upload_s = sum(s["upload_seconds"] for s in summaries)
            res[f"workers_{workers}"] = {
                "units": len(us),
                "frames": sum(s["run"]["frames_written"] for s in summaries),
                "wall_seconds": r["wall_seconds"],
                "units_per_second": r["units_per_second"],
                "ray_start_seconds": r["ray_start_seconds"],
                # Task time beyond what the unit itself measured: the depthfill process start
                # (model load included), Ray's scheduling and result passing.
                "overhead_seconds_per_unit": (r["task_seconds"] - unit_s) / len(us),
                "upload_seconds_per_unit": upload_s / len(us),
                "unit_seconds_mean": unit_s / len(us),
            }
        res["speedup_2_over_1"] = res["workers_1"]["wall_seconds"] / res["workers_2"]["wall_seconds"]
        return res
    finally:
        s3.close()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--depthfill", default=str(ROOT / "target/release/depthfill"))
    ap.add_argument("--python", default=os.environ.get("DEPTHFILL_PYTHON", sys.executable))
    ap.add_argument("--out", default=str(ROOT / "eval/fleet"))
    ap.add_argument("--work", default="/tmp/depthfill-fleet-bench")
    ap.add_argument("--big-gb", type=float, default=2.3)
    ap.add_argument("--units", type=int, default=8)
    ap.add_argument("--only", choices=["plan", "memory", "ray"], default=None)
    a = ap.parse_args()
    work, out = Path(a.work), Path(a.out)
    work.mkdir(parents=True, exist_ok=True)
    out.mkdir(parents=True, exist_ok=True)
    res_path = out / "results.json"
    res = json.loads(res_path.read_text()) if res_path.exists() else {}
    res["machine"] = f"{os.cpu_count()} cores"
    if a.only in (None, "plan"):
        res["plan"] = plan_timing(a.depthfill, work, a.big_gb, a.python)
        print(json.dumps(res["plan"]), flush=True)
    if a.only in (None, "memory"):
        res["unit_memory"] = unit_memory(a.depthfill, work)
        print(json.dumps(res["unit_memory"]), flush=True)
    if a.only in (None, "ray"):
        res["ray"] = ray_throughput(a.depthfill, work, a.python, a.units)
        print(json.dumps(res["ray"]), flush=True)
    res_path.write_text(json.dumps(res, indent=1) + "\n")
    md = ["# Fleet figures", "", f"Machine: {res['machine']}. Command: `python eval/fleet_bench.py`.", ""]
    if "plan" in res:
        md += ["| plan | log | units | median s | max s |", "|---|---:|---:|---:|---:|"]
        for k, v in res["plan"].items():
            md.append(f"| {k} | {v['log_bytes'] / 1e9:.2f} GB | {v['units']} | {v['plan_seconds_median']:.3f} | {v['plan_seconds_max']:.3f} |")
        b = res["plan"].get("big_s3")
        if b:
            md += ["", f"On S3 (moto on loopback) a plan of the big log made {b['requests_per_plan']:.0f} requests "
                   f"returning {b['bytes_per_plan'] / 1e3:.0f} kB; moto alone takes {b['moto_seconds_per_ranged_get']:.2f} s "
                   "for any ranged GET of that object (it copies the object per request)."]
        md.append("")
    if "unit_memory" in res:
        md += ["| units | log | units run | frames a unit | peak RSS MiB, max | median |", "|---|---:|---:|---:|---:|---:|"]
        for k, v in res["unit_memory"].items():
            md.append(f"| {k} | {v['log_bytes'] / 1e6:.0f} MB | {v['units']} | {v['frames_per_unit']} | "
                      f"{v['peak_rss_mib_max']:.0f} | {v['peak_rss_mib_median']:.0f} |")
        md.append("")
    if "ray" in res:
        r = res["ray"]
        md += ["| Ray workers | units | frames | wall s | units/s | overhead s/unit | upload s/unit | Ray start s |",
               "|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for w in (1, 2):
            v = r[f"workers_{w}"]
            md.append(f"| {w} | {v['units']} | {v['frames']} | {v['wall_seconds']:.1f} | {v['units_per_second']:.3f} | "
                      f"{v['overhead_seconds_per_unit']:.2f} | {v['upload_seconds_per_unit']:.3f} | {v['ray_start_seconds']:.1f} |")
        md += ["", f"2 workers over 1: {r['speedup_2_over_1']:.2f}× the throughput.", ""]
    (out / "results.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()
