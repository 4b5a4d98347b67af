"""Chooses the GAN snapshot to ship from an evaluation on the synth *val* split.

usage: python3 eval/select_snapshot.py VAL_RESULTS.json

The criterion is the issue's target, fixed before looking at any test figure: the metrics the
shipped model must win on against the best classical baseline (MSE in the holes, the vectorial
error and the five surface-normal histogram measures). Each GAN snapshot is ranked on every
metric; the snapshot with the lowest mean rank wins. Ties go to the earlier step. The table
also counts, per snapshot, the metrics on which it beats every classical method in the file.
"""
import json
import sys

# (name, getter, lower is better)
METRICS = [
    ("MSE", lambda r: r["mse_px2"], True),
    ("VE", lambda r: r["ve"], True),
    ("surface JS", lambda r: r["surface"]["js"], True),
    ("surface KL", lambda r: r["surface"]["kl"], True),
    ("surface W1", lambda r: r["surface"]["wasserstein"], True),
    ("surface HI", lambda r: r["surface"]["intersection"], False),
    ("surface corr", lambda r: r["surface"]["correlation"], False),
]


def main():
    results = json.load(open(sys.argv[1]))
    (name, rows), = [(k, v) for k, v in results.items() if k.startswith("synth val")]
    gans = [r for r in rows if r["method"].startswith("gan:")]
    classical = [r for r in rows if r["method"].startswith("classical:")]
    if not gans:
        sys.exit("no gan: methods in the file")
    ranks = {r["method"]: 0.0 for r in gans}
    for _, get, lower in METRICS:
        order = sorted(gans, key=lambda r: get(r) if lower else -get(r))
        for i, r in enumerate(order):
            ranks[r["method"]] += i / len(METRICS)

    def beats(r):
        n = 0
        for _, get, lower in METRICS:
            if all((get(r) < get(c)) if lower else (get(r) > get(c)) for c in classical):
                n += 1
        return n

    print(f"{name}\n")
    print("| snapshot | mean rank | metrics beating every classical method | " + " | ".join(m[0] for m in METRICS) + " |")
    print("|---" * (3 + len(METRICS)) + "|")
    for r in sorted(gans, key=lambda r: (ranks[r["method"]], r["method"])):
        vals = " | ".join(f"{get(r):.4g}" for _, get, _ in METRICS)
        print(f"| {r['method'][4:]} | {ranks[r['method']]:.2f} | {beats(r)}/{len(METRICS)} | {vals} |")
    for c in classical:
        vals = " | ".join(f"{get(c):.4g}" for _, get, _ in METRICS)
        print(f"| {c['method']} | | | {vals} |")
    best = min(gans, key=lambda r: (ranks[r["method"]], r["method"]))
    print(f"\nselected: {best['method'][4:]}")


if __name__ == "__main__":
    main()
