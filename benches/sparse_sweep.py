"""The filter's sparse-cloud rule on a sweep of grooms, sparse and dense.

    .venv/bin/python benches/sparse_sweep.py OUTDIR [--hairgi PATH] [--only NAME ...] [--extra GROOM ...]

Writes the grooms into OUTDIR (examples/make_groom.py with small --curves, and
hand-made ones: k x k parallel strands at several gaps, strands scattered
over a scalp, one clumped sparse groom, dense bundles), bakes the first
frame of each with `hairgi bake --no-gi` at the defaults (the hand-made ones
without a camera: --spacing 0.05 --curve-fraction 1), and prints a markdown
table of the filter's report: coverage (FilterStats::coverage, the rule's
measure), sparse weight, R, thinning distance, points kept and interior.
--hairgi runs another build's CLI (a report without coverage prints "-").
--extra adds existing scenes (baked at the defaults), e.g. /tmp/m/head.usdc.
Deterministic (fixed seeds); about a minute on 2 cores.
"""

import argparse
import json
import os
import subprocess
import sys

import numpy as np

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, os.path.join(ROOT, "tests", "fixtures"))
import make_fixtures as mf  # noqa: E402  (stage and curve helpers)

HAND_FLAGS = ["--spacing", "0.05", "--curve-fraction", "1"]
MAKE_GROOM = [("head", 30), ("head", 100), ("head", 200), ("head", 400), ("head", 600), ("head", 1000),
              ("long", 30), ("long", 100), ("long", 300), ("long", 600),
              ("fur", 200), ("fur", 1000), ("fur", 5000)]


def wavy(origin, length, amp=0.3, phase=0.0):
    return mf.open_curve(12, origin, length, amp, phase)


def write(path, strands, doc):
    st = mf.new_stage("hairgi sparse sweep: " + doc)
    mf.curves(st, "/World/Hair", [len(s) for s in strands], np.concatenate(strands), widths=[0.01],
              widths_interp="constant")
    st.GetRootLayer().Export(path)


def scalp(n, seed, clump=0.0, per=1):
    """n strands (or n clumps of `per`) rooted at random on a hemisphere of radius 10, lifted and
    hanging back, 15-25 long."""
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n * 8, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    v = v[v[:, 1] > 0.1][:n]
    t = np.linspace(0, 1, 16)[:, None]
    strands = []
    for d in v:
        for _ in range(per):
            o = 10.2 * d + (rng.normal(size=3) * clump if per > 1 else 0)
            length = rng.uniform(15, 25)
            strands.append(o + d * 3.0 * np.sin(np.pi * t / 2) + np.array([0, -1.0, -0.3]) * length * t ** 1.5
                           + 0.3 * np.sin(6 * t + rng.uniform(0, 6)) * np.array([1, 0, 1]))
    return strands


def hand_made():
    """(name, writer(path)) of the hand-made grooms (strand width 0.01, baked at spacing 0.05)."""
    out = []
    for k in (2, 4, 8):
        for g in (0.05, 0.2, 0.5, 2.0):
            out.append((f"grid{k}x{k} gap {g}", lambda p, k=k, g=g: write(
                p, [wavy((i * g, 0, j * g), 10.0) for i in range(k) for j in range(k)],
                f"{k}x{k} parallel strands {g} apart")))
    for n in (30, 100, 400):
        out.append((f"scalp {n} strands", lambda p, n=n: write(p, scalp(n, n), f"{n} strands on a scalp")))
    out.append(("scalp 20 clumps x 10", lambda p: write(p, scalp(20, 5, clump=0.1, per=10), "20 clumps of 10 strands")))
    for n, r in ((50, 0.3), (200, 0.5), (200, 1.0)):
        def bundle(p, n=n, r=r):
            rng = np.random.default_rng(3)
            write(p, [wavy(rng.normal(size=3) * r * np.array([1, 0, 1]), 10.0, phase=rng.uniform(0, 0.5))
                      + rng.normal(size=(12, 3)) * 0.02 for _ in range(n)], f"{n} strands in a bundle of radius {r}")
        out.append((f"bundle {n} r {r}", bundle))
    return out


def filter_stats(report):
    f = report["frame_reports"][0]
    bake = next(s for s in f["stages"] if s["stage"] == "bake")["stats"]
    return bake["curves_baked"], next(s for s in f["stages"] if s["stage"] == "filter")["stats"]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("outdir")
    ap.add_argument("--hairgi", default=os.path.join(os.path.dirname(sys.executable), "hairgi"))
    ap.add_argument("--only", nargs="*", help="names to run (substring match)")
    ap.add_argument("--extra", nargs="*", default=[], help="existing scenes to bake at the defaults")
    args = ap.parse_args(argv)
    os.makedirs(args.outdir, exist_ok=True)
    jobs = []
    for style, n in MAKE_GROOM:
        path = os.path.join(args.outdir, f"{style}{n}.usdc")
        jobs.append((f"make_groom {style} --curves {n}", path, [], lambda p, style=style, n=n: subprocess.run(
            [sys.executable, os.path.join(ROOT, "examples", "make_groom.py"), p, "--style", style, "--curves", str(n),
             "--frames", "2"], check=True, capture_output=True)))
    for name, writer in hand_made():
        jobs.append((name, os.path.join(args.outdir, name.replace(" ", "_") + ".usda"), HAND_FLAGS, writer))
    for path in args.extra:
        jobs.append((os.path.basename(path), path, [], None))
    print("| groom | curves baked | points | coverage | sparse weight | R | thin distance | kept | interior |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for name, path, flags, writer in jobs:
        if args.only and not any(o in name for o in args.only):
            continue
        if writer is not None and not os.path.exists(path):
            writer(path)
        stem = os.path.join(args.outdir, os.path.basename(path).rsplit(".", 1)[0] + "_out")
        proc = subprocess.run([args.hairgi, "bake", path, "--out", stem + ".usdc", "--report", stem + ".json", "--no-gi",
                               "--no-progress", "--frames", "1", *flags], capture_output=True, text=True)
        if proc.returncode != 0:
            sys.exit(f"{name}: hairgi bake exited {proc.returncode}\n{proc.stderr}")
        with open(stem + ".json") as f:
            baked, s = filter_stats(json.load(f))
        def fmt(key, spec):
            return "-" if s.get(key) is None else format(s[key], spec)
        print(f"| {name} | {baked} | {s['n_in']:,} | {fmt('coverage', '.3g')} | {fmt('sparse_weight', '.2f')} | "
              f"{s['radius']:.3g} | {fmt('thin_distance', '.3g')} | {s['n_out']:,} | {s['n_interior']:,} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
