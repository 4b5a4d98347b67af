"""Runs a depthfill plan on a Ray cluster: one Ray task per work unit, each task one
`depthfill run --manifest MANIFEST --index N` process. Ray retries a task whose worker dies
(a node lost, a process killed) and, with --retries, one whose unit failed; units are
idempotent (named by input and range, outputs renamed or uploaded whole at the end, complete
units skipped), so a retry is safe.

usage:
  python ray_driver.py --manifest units.jsonl [--address auto] [--workers N]
                       [--retries 3] [--depthfill PATH] [--threads T] [--json report.json]

--address: an existing cluster (`ray start --head` on the head node, `auto` to join it);
without it a local cluster of --workers CPUs starts. The manifest must be readable by every
worker (a shared path or an object-store URI); credentials come from each worker's environment.
Prints one JSON line per finished unit and a final summary (units, failures, seconds, Ray
overhead per unit), also written to --json.
"""
import argparse
import ctypes
import json
import os
import signal
import subprocess
import sys
import time


def die_with_parent():
    """The depthfill child ends when its Ray worker dies (Linux), so a killed worker leaves no
    orphan writing beside the retry."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def read_units(manifest):
    """The number of units of a local manifest (for an object-store manifest give --units:
    `depthfill plan` prints it)."""
    if "://" in manifest and not manifest.startswith("file://"):
        raise SystemExit(f"{manifest}: give --units N for a manifest in object storage")
    path = manifest[len("file://"):] if manifest.startswith("file://") else manifest
    with open(path) as f:
        return sum(1 for line in f if line.strip())


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--manifest", required=True)
    ap.add_argument("--address", default=None)
    ap.add_argument("--workers", type=int, default=os.cpu_count())
    ap.add_argument("--retries", type=int, default=3, help="retries of a failed or lost unit")
    ap.add_argument("--depthfill", default="depthfill")
    ap.add_argument("--threads", type=int, default=1, help="depthfill --threads per unit")
    ap.add_argument("--units", type=int, default=None, help="unit count (default: the manifest's lines)")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()

    import ray

    t0 = time.time()
    if a.address:
        ray.init(address=a.address, log_to_driver=False)
    else:
        ray.init(num_cpus=a.workers, include_dashboard=False, log_to_driver=False)
    start_s = time.time() - t0
    n = a.units if a.units is not None else read_units(a.manifest)

    @ray.remote(num_cpus=1, max_retries=a.retries, retry_exceptions=True)
    def unit(index):
        began = time.time()
        cmd = [a.depthfill, "--threads", str(a.threads), "run", "--manifest", a.manifest, "--index", str(index)]
        p = subprocess.run(cmd, capture_output=True, text=True, preexec_fn=die_with_parent)
        # 0: the unit is complete (its summary counts any frames it skipped).
        if p.returncode != 0:
            raise RuntimeError(f"unit {index}: depthfill exited {p.returncode}: {p.stderr.strip()[-2000:]}")
        return {"index": index, "exit": p.returncode, "task_seconds": time.time() - began,
                "worker_pid": os.getpid(), "last_line": (p.stderr.strip().splitlines() or [""])[-1]}

    submitted = time.time()
    refs = {unit.remote(i): i for i in range(n)}
    results, failures = [], []
    pending = list(refs)
    while pending:
        done, pending = ray.wait(pending, num_returns=1)
        for r in done:
            try:
                res = ray.get(r)
                results.append(res)
                print(json.dumps(res), flush=True)
            except Exception as e:  # noqa: BLE001 - a unit that failed after its retries
                failures.append({"index": refs[r], "error": str(e)[-2000:]})
                print(json.dumps(failures[-1]), flush=True)
    wall = time.time() - submitted
    report = {
        "units": n,
        "ok": len(results),
        "failed": len(failures),
        "failures": failures,
        "workers": a.workers if not a.address else None,
        "ray_start_seconds": start_s,
        "wall_seconds": wall,
        "units_per_second": n / wall if wall > 0 else None,
        "task_seconds": sum(r["task_seconds"] for r in results),
    }
    print(json.dumps(report), flush=True)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(report, f, indent=1)
    ray.shutdown()
    sys.exit(1 if failures else 0)


if __name__ == "__main__":
    main()
