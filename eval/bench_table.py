"""Markdown tables from `depthfill bench --json FILE`, with each issue target beside its figure.

usage: python3 eval/bench_table.py eval/bench_pipeline.json
"""
import json
import sys


def main():
    b = json.load(open(sys.argv[1]))
    p = b["pipeline_1242x375"]
    cores = b["cores"]
    full = p[f"gan_{cores}_cores"]
    one = p["gan_1_core"]
    bare = p["no_inpaint"]
    g = b["gan"]
    r = b["reproject_2048x1024"]
    ok = lambda c: "met" if c else "**not met**"
    print("| figure | measured | target |")
    print("|---|---|---|")
    print(f"| MCAP read + decode (1242×375 synth log) | {b['read_decode']['mb_per_s']:.0f} MB/s, {b['read_decode']['frames_per_s']:.0f} frames/s | |")
    print(f"| reprojection 2048×1024 | {r['mpixel_per_s']:.0f} Mpixel/s, {r['over_memcpy_floor']:.2f}× its memcpy floor ({r['memcpy_floor_ms']:.1f} ms) | ≤ 3×: {ok(r['over_memcpy_floor'] <= 3)} |")
    m = b["mesh_1242x375"]
    print(f"| grid mesh 1242×375 (exact background) | {m['grid_mpixel_per_s']:.1f} Mpixel/s, {m['grid_triangles']} triangles | |")
    print(f"| adaptive mesh 1242×375 (exact background) | {m['adaptive_mpixel_per_s']:.2f} Mpixel/s, {m['adaptive_triangles']} triangles, mean depth deviation {100 * m['adaptive_mean_depth_deviation']:.2f} % | |")
    nz = b.get("mesh_1242x375_noisy")
    if nz:
        for key, label in [("fixed_floor", "fixed 0.25 px floor"), ("noise_estimate", "floor raised to 5× the frame's noise estimate")]:
            v = nz[key]
            print(f"| adaptive mesh 1242×375 noisy frame, {label} | {v['ms']:.0f} ms, {v['triangles']} triangles, mean depth error against the exact surface {100 * v['mean_depth_error']:.2f} % (noise floor {v['noise_px']:.2f} px; the pixels themselves: {100 * nz['pixels_mean_depth_error']:.2f} %) | |")
    f = b["fill_1242x375_3holes"]
    print(f"| harmonic / Telea fill, 3 car-sized holes ({f['hole_pixels']} px) | {f['harmonic_ms']:.0f} ms / {f['telea_ms']:.0f} ms | |")
    size = next(k for k in g if k.startswith("region_"))
    print(f"| GAN, one {size[7:-3]} region | {g[size]:.0f} ms | |")
    print(f"| GAN, 1242×375 frame with 3 car-sized holes | {g['frame_1242x375_3holes_ms']:.0f} ms | ≤ 250 ms: {ok(g['frame_1242x375_3holes_ms'] <= 250)} |")
    print(f"| GAN, 2048×1024 frame with 3 car-sized holes | {g['frame_2048x1024_3holes_ms']:.0f} ms | |")
    print(f"| pipeline, shipped GAN, Rerun + MCAP, {cores} cores | {full['frames_per_s']:.2f} frames/s | ≥ 4: {ok(full['frames_per_s'] >= 4)} |")
    print(f"| pipeline, the same on 1 core | {one['frames_per_s']:.2f} frames/s ({p['speedup_all_cores_over_1']:.2f}× from 1 to {cores} cores) | scales with cores |")
    print(f"| pipeline without the inpainting stage (`--inpainter none`) | {bare['frames_per_s']:.2f} frames/s | |")
    nm = p["gan_no_mesh"]
    print(f"| pipeline, shipped GAN, Rerun + MCAP, `--mesh none` | {nm['frames_per_s']:.2f} frames/s | |")
    nf = p.get("gan_fusion_off")
    if nf:
        print(f"| pipeline, shipped GAN, Rerun + MCAP, `--fusion-window 0` (the runs above fuse ±10 frames) | {nf['frames_per_s']:.2f} frames/s (fusion on: {p['fusion_on_over_off_fps']:.2f}× of that) | |")
    print(f"| everything but inpainting, over inpainting (stage seconds) | {p['other_stages_over_inpaint']:.2f} | ≤ 0.10: {ok(p['other_stages_over_inpaint'] <= 0.10)} |")
    if "other_cpu_over_inpaint_cpu" in p:
        print(f"| everything but inpainting, over inpainting (CPU time: the `none` run against the GAN run's extra) | {p['other_cpu_over_inpaint_cpu']:.2f} | ≤ 0.10: {ok(p['other_cpu_over_inpaint_cpu'] <= 0.10)} |")
    cum = p.get("other_cpu_cumulative")
    if cum:
        names = {"read_reproject": "read + decode + fusion + reprojection, no outputs",
                 "mcap_uncompressed": "+ MCAP output, uncompressed",
                 "mcap_zstd": "+ zstd chunk compression",
                 "rerun": "+ Rerun recording",
                 "adaptive_mesh": "+ adaptive mesh (the default run)"}
        inp = p["inpaint_cpu_ms_per_frame"]
        print()
        print(f"Where the CPU outside inpainting goes (`--inpainter none` runs, one stage added per row; inpainting itself costs {inp:.0f} ms a frame, so the 10 % budget is {0.1 * inp:.0f} ms):\n")
        print("| run | CPU ms/frame | stage adds | total over inpainting |")
        print("|---|---|---|---|")
        prev = 0.0
        for c in cum:
            v = c["cpu_ms_per_frame"]
            print(f"| {names.get(c['adds'], c['adds'])} | {v:.0f} | {v - prev:+.0f} | {v / inp:.2f} |")
            prev = v
    print()
    print("Per-stage milliseconds per frame (work done in each stage's thread, not waits):\n")
    print("| run | read | fusion | inpaint | geometry | sinks | wall s | CPU ms/frame | peak RSS MiB |")
    print("|---|---|---|---|---|---|---|---|---|")
    runs = [(f"GAN, {cores} cores", full), ("GAN, 1 core", one), ("no inpainting", bare),
            ("GAN, no meshing", p["gan_no_mesh"])]
    if nf:
        runs.append(("GAN, fusion off", nf))
    for name, run in runs:
        s = run["ms_per_frame"]
        cpu = run.get("cpu_ms_per_frame")
        cpu = f"{cpu:.0f}" if cpu is not None else "–"
        fu = s.get("fusion", 0.0)
        print(f"| {name} | {s['read']:.0f} | {fu:.0f} | {s['inpaint']:.0f} | {s['geometry']:.0f} | {s['sinks']:.0f} | {run['wall_s']:.1f} | {cpu} | {run['peak_rss_mib']:.0f} |")
    print()
    mem = b["memory_320x160"]
    print("| outputs (320×160, `classical:row`) | peak RSS, short log | peak RSS, long log | long / short | target ≤ 1.15 |")
    print("|---|---|---|---|---|")
    for name, label in [("mcap_only", "MCAP only"), ("rerun_and_mcap", "Rerun file + MCAP")]:
        v = mem[name]
        short, long_ = sorted((k for k in v if k.startswith("peak_rss")), key=lambda k: int(k.split("_")[3]))
        print(f"| {label} | {v[short]:.1f} MiB ({short.split('_')[3]} frames) | {v[long_]:.1f} MiB ({long_.split('_')[3]} frames) | {v['long_over_short']:.3f} | {ok(v['long_over_short'] <= 1.15)} |")
    small = b.get("memory_16x8_rerun_and_mcap")
    if small:
        short, long_ = sorted((k for k in small if k.startswith("peak_rss")), key=lambda k: int(k.split("_")[3]))
        print()
        print("| outputs (16×8, `classical:row`) | peak RSS, short log | peak RSS, long log | long / short | target ≤ 1.3 | bytes kept per frame |")
        print("|---|---|---|---|---|---|")
        print(f"| Rerun file + MCAP | {small[short]:.1f} MiB ({short.split('_')[3]} frames) | {small[long_]:.1f} MiB ({long_.split('_')[3]} frames) | {small['long_over_short']:.3f} | {ok(small['long_over_short'] <= 1.3)} | {small['bytes_per_frame']:.0f} |")


if __name__ == "__main__":
    main()
