"""portalfarm beside Mitsuba 3 on a portal-free scene (default scenes/spheres.obj).

Run through run.sh (it makes the venv and builds portalfarm). Steps:

1. At each spp of --spp, render with `portalfarm render --integrator path
   --portal-light none` and with each Mitsuba variant of --variants:
   `scalar_rgb`, `llvm_ad_rgb` (after one untimed warm-up render of the
   same size, so JIT compilation is not counted), and `llvm_ad_rgb` with
   the stratified samplers `ldsampler` and `multijitter` (Mitsuba's default
   `independent` is not stratified; portalfarm's Owen-scrambled Sobol is,
   so only those errors compare at equal spp), all to EXR. Times are of the
   render call alone (portalfarm prints its own; scene loading is excluded
   for all), the fastest of --repeat rounds that alternate the renderers.
2. A high-spp reference from each renderer, as --ref-parts independent
   renders of --ref-spp samples with different seeds (portalfarm; Mitsuba
   llvm_ad_rgb, which computes the same estimator as scalar_rgb).
3. Agreement: the two references are compared in blocks of --block pixels;
   the per-block noise is estimated from the spread of the parts. It reports
   the mean radiance of both with its standard error, mean z^2 over blocks
   (about 1 when both converge to the same image) and the worst blocks.
4. RMSE of every timed render against the shared reference (the mean of both
   references when they agree, else each renderer's own is reported too).

Writes results.json, results.md and the EXR files into --out.
"""

import argparse
import json
import os
import re
import subprocess
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import mitsuba_scene  # noqa: E402


def read_exr(path):
    import mitsuba as mi

    arr = np.array(mi.Bitmap(path), dtype=np.float64)
    return arr[:, :, :3]


def render_portalfarm(args, spp, seed, out):
    cmd = [
        args.portalfarm, "render", args.scene, "-o", out,
        "--width", str(args.width), "--height", str(args.height),
        "--spp", str(spp), "--seed", str(seed),
        "--integrator", "path", "--portal-light", "none",
        "--max-depth", str(args.max_depth), "-q",
    ]
    if args.threads:
        cmd += ["--threads", str(args.threads)]
    t0 = time.perf_counter()
    res = subprocess.run(cmd, check=True, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    m = re.search(r"([0-9.]+) s,", res.stdout)
    if not m:
        raise RuntimeError(f"unexpected portalfarm output: {res.stdout!r}")
    return float(m.group(1)), wall


def worker(a):
    """Runs in a subprocess: one Mitsuba variant, a list of (spp, seed, out)."""
    import drjit as dr
    import mitsuba as mi

    mi.set_variant(a.variant)
    sampler = a.sampler
    if a.threads:
        mi.set_log_level(mi.LogLevel.Warn)
        # DRJIT_NUM_THREADS (set by the caller) is not heeded by every
        # Dr.Jit release; the pool's own setter is.
        if hasattr(dr, "set_thread_count"):
            dr.set_thread_count(a.threads)
    threads = dr.thread_count() if hasattr(dr, "thread_count") else None
    desc = mitsuba_scene.parse(a.scene)
    jobs = json.loads(a.jobs)
    results = []
    warm = a.variant.startswith("llvm")
    for spp, seed, out in jobs:
        scene = mi.load_dict(
            mitsuba_scene.to_mitsuba(desc, a.width, a.height, spp,
                                     mitsuba_scene.mitsuba_depth(a.max_depth), mi, sampler)
        )
        if warm:
            img = mi.render(scene, spp=spp, seed=seed + 7919)
            dr.eval(img)
            dr.sync_thread()
        t0 = time.perf_counter()
        img = mi.render(scene, spp=spp, seed=seed)
        dr.eval(img)
        dr.sync_thread()
        secs = time.perf_counter() - t0
        mi.Bitmap(img).write(out)
        results.append({"spp": spp, "seed": seed, "seconds": secs, "out": out, "threads": threads})
    print(json.dumps(results))


def run_mitsuba(args, spec, jobs):
    """Renders `jobs` with Mitsuba; `spec` is VARIANT or VARIANT:SAMPLER."""
    variant, _, sampler = spec.partition(":")
    cmd = [
        sys.executable, os.path.abspath(__file__), "--worker", "--variant", variant,
        "--sampler", sampler or "independent",
        "--scene", args.scene, "--width", str(args.width), "--height", str(args.height),
        "--max-depth", str(args.max_depth), "--jobs", json.dumps(jobs),
        "--threads", str(args.threads),
    ]
    env = dict(os.environ)
    if args.threads:
        # Dr.Jit's and Mitsuba's pools both follow this.
        env["DRJIT_NUM_THREADS"] = str(args.threads)
    res = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env)
    return json.loads(res.stdout.strip().splitlines()[-1])


def rmse(a, b):
    return float(np.sqrt(np.mean((a - b) ** 2)))


def blocks(img, k):
    h, w, c = img.shape
    h2, w2 = h // k, w // k
    return img[: h2 * k, : w2 * k].reshape(h2, k, w2, k, c).mean(axis=(1, 3))


def agreement(parts_a, parts_b, k):
    """Compares the means of two sets of independent renders, block-wise."""
    a = np.mean(parts_a, axis=0)
    b = np.mean(parts_b, axis=0)
    ba = np.array([blocks(p, k) for p in parts_a])
    bb = np.array([blocks(p, k) for p in parts_b])
    # Variance of each block's mean: per-pixel variance over the parts
    # (pixels are independent), averaged over the block, so the estimate has
    # k*k*(parts-1) degrees of freedom and z is close to normal.
    va = blocks(np.var(parts_a, axis=0, ddof=1), k) / (k * k * len(parts_a))
    vb = blocks(np.var(parts_b, axis=0, ddof=1), k) / (k * k * len(parts_b))
    diff = ba.mean(axis=0) - bb.mean(axis=0)
    # Pixels without noise (the sky seen directly is exactly the background
    # in both) differ only by float rounding: floor the variance there.
    scale = np.maximum(np.abs(ba.mean(axis=0)), np.abs(bb.mean(axis=0)))
    floor = (1e-5 * scale) ** 2 + 1e-30
    z = diff / np.sqrt(va + vb + floor)
    # Blocks at the floor (40 % of this frame is flat sky) have z near 0 by
    # construction: counted in, they pulled the mean of z² to about 0.6
    # where agreement gives 1, hiding a variance excess or a small bias.
    # The test is over each channel's blocks with noise in that channel.
    noisy_c = (va + vb) > floor
    noisy = noisy_c.any(axis=2)
    zn = np.where(noisy_c, z, 0.0)[noisy]
    n_noisy = int(noisy.sum())
    n_c = noisy_c.sum(axis=(0, 1))
    mean_a = a.reshape(-1, 3).mean(axis=0)
    mean_b = b.reshape(-1, 3).mean(axis=0)
    se_a = np.array([p.reshape(-1, 3).mean(axis=0) for p in parts_a]).std(axis=0, ddof=1) / np.sqrt(len(parts_a))
    se_b = np.array([p.reshape(-1, 3).mean(axis=0) for p in parts_b]).std(axis=0, ddof=1) / np.sqrt(len(parts_b))
    # The block row holding most of the disagreement (the horizon, where
    # Mitsuba's floor is a finite rectangle), and the test without it: a
    # row picked after the fact, so its mean z² runs a percent or two low.
    wr = int(np.argmax((np.where(noisy_c, z, 0.0) ** 2).sum(axis=(1, 2))))
    keep_c = noisy_c.copy()
    keep_c[wr] = False
    keep = keep_c.any(axis=2)
    n_k = keep_c.sum(axis=(0, 1))
    worst = np.dstack(np.unravel_index(np.argsort(-np.abs(z).max(axis=2), axis=None)[:5], z.shape[:2]))[0]
    return {
        "mean_portalfarm": mean_a.tolist(),
        "mean_portalfarm_se": se_a.tolist(),
        "mean_mitsuba": mean_b.tolist(),
        "mean_mitsuba_se": se_b.tolist(),
        "mean_z": ((mean_a - mean_b) / np.sqrt(se_a**2 + se_b**2)).tolist(),
        "block": k,
        "blocks": int(z.shape[0] * z.shape[1]),
        "blocks_noisy": n_noisy,
        # Per channel, over its noisy blocks; with n blocks, agreement gives
        # 1 within about sqrt(2 / n) (z² of one z has variance 2).
        "mean_z2": [float(np.mean(z[..., c][noisy_c[..., c]] ** 2)) if n_c[c] else 0.0 for c in range(3)],
        "mean_z2_se": [float(np.sqrt(2.0 / max(int(n), 1))) for n in n_c],
        # Blocks past 4 in a noisy channel, of those noisy in any.
        "frac_abs_z_gt_4": float(np.mean(np.abs(zn).max(axis=1) > 4)) if n_noisy else 0.0,
        "without_worst_row": {
            "row": wr,
            "pixels_y": f"{wr * k}..{wr * k + k - 1}",
            "blocks_noisy": int(keep.sum()),
            "mean_z2": [float(np.mean(z[..., c][keep_c[..., c]] ** 2)) if n_k[c] else 0.0 for c in range(3)],
            "mean_z2_se": [float(np.sqrt(2.0 / max(int(n), 1))) for n in n_k],
            "frac_abs_z_gt_4": float(np.mean(np.abs(np.where(keep_c, z, 0.0)).max(axis=2)[keep] > 4))
            if keep.any() else 0.0,
        },
        "worst_blocks": [
            {"bx": int(x), "by": int(y), "pixels": f"x {x*k}..{x*k+k-1}, y {y*k}..{y*k+k-1}",
             "z": z[y, x].tolist(), "portalfarm": ba.mean(axis=0)[y, x].tolist(),
             "mitsuba": bb.mean(axis=0)[y, x].tolist()}
            for y, x in worst
        ],
        "rmse_between_references": rmse(a, b),
        "rmse_portalfarm_ref_own": float(np.sqrt(np.mean(np.var(parts_a, axis=0, ddof=1)) / len(parts_a))),
        "rmse_mitsuba_ref_own": float(np.sqrt(np.mean(np.var(parts_b, axis=0, ddof=1)) / len(parts_b))),
    }, a, b, z


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--variant", default="scalar_rgb")
    p.add_argument("--jobs", default="[]")
    p.add_argument("--scene", default="scenes/spheres.obj")
    p.add_argument("--portalfarm", default="target/release/portalfarm")
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--spp", default="16,64", help="comma-separated spp of the timed renders")
    p.add_argument("--max-depth", type=int, default=8, help="portalfarm's count of surface bounces")
    p.add_argument("--ref-spp", type=int, default=256)
    p.add_argument("--ref-parts", type=int, default=4)
    p.add_argument("--block", type=int, default=8)
    p.add_argument("--threads", type=int, default=0, help="threads for both (0: all cores)")
    p.add_argument("--repeat", type=int, default=3,
                   help="timed rounds per renderer and spp, alternating renderers; the fastest counts")
    p.add_argument("--variants",
                   default="scalar_rgb,llvm_ad_rgb,llvm_ad_rgb:ldsampler,llvm_ad_rgb:multijitter",
                   help="Mitsuba variants to time, each VARIANT or VARIANT:SAMPLER "
                        "(sampler plugin, default independent; e.g. llvm_ad_rgb:ldsampler)")
    p.add_argument("--sampler", default="independent", help=argparse.SUPPRESS)
    p.add_argument("--out", default="benches/results/peers")
    p.add_argument("--analyze-only", action="store_true",
                   help="reuse the renders of results.json in --out; only recompute the comparison")
    args = p.parse_args()
    if args.repeat < 1:
        p.error("--repeat must be at least 1")
    if args.worker:
        worker(args)
        return
    os.makedirs(args.out, exist_ok=True)
    spps = [int(s) for s in args.spp.split(",") if s]
    variants = [v for v in args.variants.split(",") if v]
    import mitsuba as mi

    rows = []
    if args.analyze_only:
        with open(os.path.join(args.out, "results.json")) as f:
            old = json.load(f)
        rows = [{k: v for k, v in r.items() if not k.startswith("rmse") and k != "mean"} for r in old["rows"]]
        spps = []
    for spp in spps:
        # Rounds alternate the renderers, so load from elsewhere on the
        # machine falls on all of them alike; each keeps its fastest round.
        times, threads = {}, {}
        for rnd in range(args.repeat):
            out = os.path.join(args.out, f"portalfarm-{spp}spp.exr")
            secs, wall = render_portalfarm(args, spp, 1, out)
            times.setdefault("portalfarm", []).append(secs)
            print(f"round {rnd}: portalfarm {spp} spp: {secs:.3f} s", file=sys.stderr)
            for v in variants:
                out = os.path.join(args.out, f"mitsuba-{v.replace(':', '-')}-{spp}spp.exr")
                r = run_mitsuba(args, v, [[spp, 1, out]])[0]
                times.setdefault(f"mitsuba {v}", []).append(r["seconds"])
                threads[v] = r.get("threads")
                print(f"round {rnd}: mitsuba {v} {spp} spp: {r['seconds']:.3f} s", file=sys.stderr)
        rows.append({"renderer": "portalfarm", "spp": spp, "seconds": min(times["portalfarm"]),
                     "seconds_rounds": times["portalfarm"], "process_wall": wall,
                     "out": os.path.join(args.out, f"portalfarm-{spp}spp.exr")})
        for v in variants:
            rows.append({"renderer": f"mitsuba {v}", "spp": spp, "seconds": min(times[f"mitsuba {v}"]),
                         "seconds_rounds": times[f"mitsuba {v}"], "threads": threads[v],
                         "out": os.path.join(args.out, f"mitsuba-{v.replace(':', '-')}-{spp}spp.exr")})

    # References: independent parts with seeds 100, 101, ...
    ref_pf, ref_mi = [], []
    t0 = time.perf_counter()
    for i in range(args.ref_parts):
        out = os.path.join(args.out, f"ref-portalfarm-{args.ref_spp}spp-part{i}.exr")
        if not args.analyze_only:
            render_portalfarm(args, args.ref_spp, 100 + i, out)
        ref_pf.append(read_exr(out))
    t_ref_pf = time.perf_counter() - t0
    jobs = [[args.ref_spp, 100 + i, os.path.join(args.out, f"ref-mitsuba-{args.ref_spp}spp-part{i}.exr")]
            for i in range(args.ref_parts)]
    t0 = time.perf_counter()
    if not args.analyze_only:
        # Independent samples, whichever samplers are timed: the parts'
        # spread is the noise estimate of the agreement test.
        ref_variant = "llvm_ad_rgb" if any(v.startswith("llvm_ad_rgb") for v in variants) else variants[0]
        run_mitsuba(args, ref_variant.partition(":")[0], jobs)
    t_ref_mi = time.perf_counter() - t0
    if args.analyze_only:
        t_ref_pf = old["reference"]["seconds_portalfarm"]
        t_ref_mi = old["reference"]["seconds_mitsuba"]
    ref_mi = [read_exr(j[2]) for j in jobs]
    agree, a, b, z = agreement(ref_pf, ref_mi, args.block)
    shared = 0.5 * (a + b)
    mi.Bitmap(shared.astype(np.float32)).write(os.path.join(args.out, "reference-shared.exr"))
    mi.Bitmap(a.astype(np.float32)).write(os.path.join(args.out, "reference-portalfarm.exr"))
    mi.Bitmap(b.astype(np.float32)).write(os.path.join(args.out, "reference-mitsuba.exr"))
    # |z| per block as an image (brighter = further apart), for a look.
    zmax = np.abs(z).max(axis=2)
    zimg = np.clip(zmax / 8.0, 0, 1).repeat(args.block, 0).repeat(args.block, 1)
    mi.util.write_bitmap(os.path.join(args.out, "agreement-absz.png"),
                         np.dstack([zimg] * 3).astype(np.float32), write_async=False)
    for r in rows:
        img = read_exr(r["out"])
        r["rmse_shared"] = rmse(img, shared)
        r["rmse_vs_portalfarm_ref"] = rmse(img, a)
        r["rmse_vs_mitsuba_ref"] = rmse(img, b)
        r["mean"] = img.reshape(-1, 3).mean(axis=0).tolist()
    result = {
        "scene": args.scene, "width": args.width, "height": args.height,
        "max_depth_portalfarm": args.max_depth,
        "max_depth_mitsuba": mitsuba_scene.mitsuba_depth(args.max_depth),
        "mitsuba_version": mi.__version__, "threads": args.threads or os.cpu_count(),
        "repeat": old.get("repeat", 1) if args.analyze_only else args.repeat,
        "rows": rows, "agreement": agree,
        "reference": {"spp_per_part": args.ref_spp, "parts": args.ref_parts,
                      "seconds_portalfarm": t_ref_pf, "seconds_mitsuba": t_ref_mi},
    }
    with open(os.path.join(args.out, "results.json"), "w") as f:
        json.dump(result, f, indent=2)
    md = table(result)
    with open(os.path.join(args.out, "results.md"), "w") as f:
        f.write(md)
    print(md)


def table(r):
    lines = [
        f"### portalfarm beside Mitsuba {r['mitsuba_version']}: {r['scene']}, {r['width']}x{r['height']}, "
        f"path tracer, max depth {r['max_depth_portalfarm']} bounces (Mitsuba max_depth {r['max_depth_mitsuba']}), "
        f"{r['threads']} threads",
        "",
        f"Render seconds: the fastest of {r.get('repeat', 1)} rounds that alternate the renderers "
        "(the same seed each round, so the same image).",
        "",
        "| renderer | spp | render seconds | portalfarm's time / this | RMSE vs shared reference "
        "| seconds to portalfarm's RMSE at this spp (t × (RMSE / RMSE_pf)²) |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    pf = {row["spp"]: row for row in r["rows"] if row["renderer"] == "portalfarm"}
    for row in r["rows"]:
        p = pf[row["spp"]]
        ratio = p["seconds"] / row["seconds"] if row["seconds"] > 0 else float("nan")
        t_eq = row["seconds"] * (row["rmse_shared"] / p["rmse_shared"]) ** 2
        lines.append(f"| {row['renderer']} | {row['spp']} | {row['seconds']:.3f} | {ratio:.2f} "
                     f"| {row['rmse_shared']:.4e} | {t_eq:.3f} |")
    a = r["agreement"]
    ref = r["reference"]
    fmt = lambda v: "(" + ", ".join(f"{x:.5f}" for x in v) + ")"  # noqa: E731
    lines += [
        "",
        f"References: {ref['parts']} independent renders of {ref['spp_per_part']} spp from each renderer "
        f"(Mitsuba: llvm_ad_rgb); own RMSE about {a['rmse_portalfarm_ref_own']:.2e} (portalfarm) and "
        f"{a['rmse_mitsuba_ref_own']:.2e} (Mitsuba); RMSE between them {a['rmse_between_references']:.3e}.",
        "",
        f"- mean radiance: portalfarm {fmt(a['mean_portalfarm'])} ± {fmt(a['mean_portalfarm_se'])}, "
        f"Mitsuba {fmt(a['mean_mitsuba'])} ± {fmt(a['mean_mitsuba_se'])}; z = {fmt(a['mean_z'])}",
        f"- {a['blocks']} blocks of {a['block']}x{a['block']} pixels, {a['blocks_noisy']} of them with noise "
        f"(the rest, flat sky, are exact in both and left out): mean z² per channel = {fmt(a['mean_z2'])} "
        f"(1 ± {fmt(a['mean_z2_se'])} when both converge to the same image), |z| > 4 in "
        f"{100 * a['frac_abs_z_gt_4']:.2f}% of those blocks",
    ]
    if "without_worst_row" in a:
        w = a["without_worst_row"]
        lines.append(
            f"- without the block row that disagrees most (y {w['pixels_y']}): {w['blocks_noisy']} blocks with "
            f"noise, mean z² per channel = {fmt(w['mean_z2'])} (1 ± {fmt(w['mean_z2_se'])}), |z| > 4 in "
            f"{100 * w['frac_abs_z_gt_4']:.2f}% of them")
    lines += [
        "- worst blocks: " + "; ".join(
            f"{w['pixels']}: z {fmt(w['z'])}, portalfarm {fmt(w['portalfarm'])}, Mitsuba {fmt(w['mitsuba'])}"
            for w in a["worst_blocks"][:3]),
        "",
    ]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
