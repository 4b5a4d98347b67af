"""Chooses the GAN snapshot to ship from an evaluation on the synth *val* split.

usage: python3 eval/select_snapshot.py [--fidelity] VAL_RESULTS.json...

The criterion is fixed before looking at any test figure. By default it is the metrics the
shipped model must win on against the best classical baseline (MSE in the holes, the vectorial
error and the five surface-normal histogram measures). With --fidelity it is MSE, MAE and the
vectorial error, the measures of the real-data targets. Each GAN snapshot is ranked on every
metric of every file given (e.g. the val split with drawn-noise inputs and with matcher-made
inputs); the snapshot with the lowest mean rank wins. Ties go to the earlier name. The table
also counts, per snapshot, the metrics on which it beats every classical method.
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
FIDELITY = [
    ("MSE", lambda r: r["mse_px2"], True),
    ("MAE", lambda r: r["mae_px"], True),
    ("VE", lambda r: r["ve"], True),
]


def main():
    args = sys.argv[1:]
    metrics = METRICS
    if args and args[0] == "--fidelity":
        metrics, args = FIDELITY, args[1:]
    if not args:
        sys.exit(__doc__)
    ranks, beaten, tables = {}, {}, []
    for path in args:
        results = json.load(open(path))
        (name, rows), = [(k, v) for k, v in results.items() if k.startswith("synth val")]
        gans = [r for r in rows if r["method"].startswith("gan:")]
        classical = [r for r in rows if r["method"].startswith("classical:")]
        if not gans:
            sys.exit(f"{path}: no gan: methods in the file")
        for _, get, lower in metrics:
            order = sorted(gans, key=lambda r: get(r) if lower else -get(r))
            for i, r in enumerate(order):
                ranks[r["method"]] = ranks.get(r["method"], 0.0) + i / (len(metrics) * len(args))
        for r in gans:
            beaten[r["method"]] = beaten.get(r["method"], 0) + sum(
                all((get(r) < get(c)) if lower else (get(r) > get(c)) for c in classical)
                for _, get, lower in metrics
            )
        tables.append((path, name, gans, classical))
    total = len(metrics) * len(args)
    for path, name, gans, classical in tables:
        print(f"{name} ({path})\n")
        print("| snapshot | mean rank (all files) | metrics beating every classical method (all files) | " + " | ".join(m[0] for m in metrics) + " |")
        print("|---" * (3 + len(metrics)) + "|")
        for r in sorted(gans, key=lambda r: (ranks[r["method"]], r["method"])):
            vals = " | ".join(f"{get(r):.4g}" for _, get, _ in metrics)
            print(f"| {r['method'][4:]} | {ranks[r['method']]:.2f} | {beaten[r['method']]}/{total} | {vals} |")
        for c in classical:
            vals = " | ".join(f"{get(c):.4g}" for _, get, _ in metrics)
            print(f"| {c['method']} | | | {vals} |")
        print()
    best = min(ranks, key=lambda m: (ranks[m], m))
    print(f"selected: {best[4:]}")


if __name__ == "__main__":
    main()
