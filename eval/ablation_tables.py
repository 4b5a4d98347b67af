"""The paper's Tables 1 and 2 from a `depthfill eval` results.json of the ablation models.

usage: python3 eval/ablation_tables.py eval/ablation/results.json > eval/ablation/tables.md

Methods named gan:runs/ablation/VARIANT/... or gan:runs/urban-v1/... (the `full` variant) are
labelled by variant; classical methods keep their names. Table 1: MSE (0-255 scale, as the
paper reports it) and VE; Table 2: the surface-normal histogram distances.
"""
import json
import re
import sys

ORDER = ["ca", "ca-vl", "sa-vl", "full"]


def variant(method):
    path = method[4:]
    for v in ORDER:
        if f"/ablation/{v}/" in path:
            return v
    return "full" if "urban-v1" in path else path


def label(method):
    """`variant @ step` for GAN snapshots, the method name otherwise."""
    if not method.startswith("gan:"):
        return method
    m = re.search(r"generator_step0*(\d+)", method)
    return f"{variant(method)} @ {m.group(1)}" if m else variant(method)


def rows(results):
    rank = {v: i for i, v in enumerate(ORDER)}

    def key(r):
        m = r["method"]
        if not m.startswith("gan:"):
            return (len(ORDER), 0, m)
        step = re.search(r"generator_step0*(\d+)", m)
        return (rank.get(variant(m), len(ORDER)), int(step.group(1)) if step else 0, m)

    return [(label(r["method"]), r) for r in sorted(results, key=key)]


def table(data, title, columns, cells):
    """One table per dataset: `columns` after the variant, `cells(result)` their texts."""
    print(f"### {title}\n")
    for name, results in sorted(data.items()):
        print(f"**{name}**\n")
        print("| variant | " + " | ".join(columns) + " |")
        print("|---" * (len(columns) + 1) + "|")
        for lab, r in rows(results):
            print(f"| {lab} | " + " | ".join(cells(r)) + " |")
        print()


def main():
    data = json.load(open(sys.argv[1]))
    table(data, "Table 1 analogue: reconstruction error in the holes",
          ["MSE (0–255)", "MSE px²", "MAE px", "VE"],
          lambda r: [f"{r['mse_255']:.2f}", f"{r['mse_px2']:.3f}", f"{r['mae_px']:.3f}", f"{r['ve']:.4f}"])
    table(data, "Table 2 analogue: surface-normal distributions, generated vs ground truth",
          ["JS ↓", "KL ↓", "W1 ↓", "HI ↑", "corr ↑"],
          lambda r: [f"{r['surface']['js']:.4f}", f"{r['surface']['kl']:.4f}",
                     f"{r['surface']['wasserstein']:.4f}", f"{r['surface']['intersection']:.3f}",
                     f"{r['surface']['correlation']:.3f}"])


if __name__ == "__main__":
    main()
