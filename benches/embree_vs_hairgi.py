#!/usr/bin/env python
"""hairgi's AO against Embree ray-traced AO at equal error, on the example groom.

    .venv/bin/python benches/embree_vs_hairgi.py [--scene S.usdc] [--workdir DIR]
        [--points N] [--reference-rays 1024] [--max-rays 512] [--threads T] [--json OUT]

1. Bakes the scene with ``hairgi bake`` (default: the example groom, 3000
   curves, 4 frames, generated with examples/make_groom.py) and reads the GI
   and total seconds per frame from the run report.
2. Per frame, builds the Embree ground-truth scene (every curve as a tube, every
   mesh; :mod:`hairgi.groundtruth`) and traces, at N random hair points of the
   bake (same positions and normals), a reference with ``--reference-rays`` rays
   and, with independent rays, estimates with K = 1, 2, 4, ..., ``--max-rays``.
3. Error = mean |ao − reference| over the N points, for hairgi and for each K.
   The K whose error equals hairgi's is found by log-log interpolation; Embree's
   time at that K for *all* the frame's points is build time + the measured
   trace time on N points scaled by (points / N) — tracing is linear in the
   number of points (each point's rays are independent).

Both errors include the reference's own noise (the same for both, since it is
the same reference). Prints the table; ``--json`` writes every number.
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def bake(scene, out, report, threads, extra=(), reuse=False):
    """Runs hairgi bake; with ``reuse`` and an existing output and report, reads
    those instead (its CPU seconds are then unknown: None)."""
    if reuse and Path(out).exists() and Path(report).exists():
        return _bake_result(report, None, None)
    cmd = [sys.executable, "-m", "hairgi", "bake", str(scene), "--out", str(out), "--report", str(report), "--no-progress"]
    if threads:
        cmd += ["--threads", str(threads)]
    cmd += list(extra)
    t0 = time.perf_counter()
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run(cmd, check=True)
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    wall = time.perf_counter() - t0
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    return _bake_result(report, wall, cpu)


def _bake_result(report, wall, cpu):
    rep = json.loads(Path(report).read_text())
    frames = []
    for f in rep["frame_reports"]:
        stages = {s["stage"]: s for s in f["stages"]}
        frames.append({"time": f.get("time"), "gi_seconds": stages.get("gi", {}).get("seconds", 0.0),
                       "total_seconds": float(sum(s["seconds"] for s in f["stages"])),
                       "n_points": int(stages.get("write", stages.get("gi", {})).get("n_out", 0)),
                       "stages": {k: v["seconds"] for k, v in stages.items()}})
    # The report has wall seconds per stage; the bake's CPU seconds (one
    # number, from rusage) are shared out over frames in proportion to them.
    tot = sum(f["total_seconds"] for f in frames) or 1.0
    for f in frames:
        f["cpu_seconds_share"] = None if cpu is None else cpu * f["total_seconds"] / tot
    return {"wall_seconds": wall, "cpu_seconds": cpu, "report_seconds": rep.get("seconds"), "frames": frames}


def k_at_error(ks, errors, target):
    """K at which the error curve (decreasing in K) reaches ``target``, log-log
    interpolated; None when the curve never gets that low."""
    ks, errors = np.asarray(ks, float), np.asarray(errors, float)
    if target >= errors[0]:
        return float(ks[0])
    for i in range(len(ks) - 1):
        if errors[i] >= target >= errors[i + 1]:
            if errors[i] == errors[i + 1]:
                return float(ks[i])
            f = (math.log(errors[i]) - math.log(target)) / (math.log(errors[i]) - math.log(errors[i + 1]))
            return float(math.exp(math.log(ks[i]) + f * (math.log(ks[i + 1]) - math.log(ks[i]))))
    return None


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", help="scene to bake (default: generate the example groom)")
    ap.add_argument("--curves", type=int, default=3000, help="example groom curves (default: 3000)")
    ap.add_argument("--frames", type=int, default=4, help="example groom frames (default: 4)")
    ap.add_argument("--workdir", help="where the scene, bake and report go (default: a temporary folder)")
    ap.add_argument("--points", type=int, default=2000, help="hair points per frame traced (default: 2000)")
    ap.add_argument("--reference-rays", type=int, default=1024, help="rays of the reference (default: 1024)")
    ap.add_argument("--max-rays", type=int, default=512, help="largest K (default: 512)")
    ap.add_argument("--threads", type=int, default=0, help="hairgi bake --threads (default: 0 = all cores)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--reuse", action="store_true", help="reuse bakes already in --workdir (their CPU seconds are not known)")
    ap.add_argument("--first-frame-only", action="store_true", help="bake and compare only the stage's start frame")
    ap.add_argument("--sweep", action="append", default=[], metavar="FLAGS",
                    help="also bake the first frame with these extra hairgi bake flags (e.g. '--max-solid-angle 0.01') "
                         "and measure its error against the same reference; repeatable")
    args = ap.parse_args(argv)

    from pxr import Usd, UsdGeom

    from hairgi import groundtruth as gt
    from hairgi import verify as hv

    work = Path(args.workdir or tempfile.mkdtemp(prefix="hairgi_bench_"))
    work.mkdir(parents=True, exist_ok=True)
    scene = Path(args.scene) if args.scene else work / "groom.usdc"
    if not args.scene:
        subprocess.run([sys.executable, str(ROOT / "examples" / "make_groom.py"), str(scene), "--curves",
                        str(args.curves), "--frames", str(args.frames)], check=True)
    out, report = work / "groom_gi.usdc", work / "groom_gi.report.json"
    first = []
    if args.first_frame_only:
        st0 = Usd.Stage.Open(str(scene))
        if st0.HasAuthoredTimeCodeRange():
            first = ["--frames", f"{st0.GetStartTimeCode():g}"]
    baked = bake(scene, out, report, args.threads, first, args.reuse)

    inp, outs = Usd.Stage.Open(str(scene)), Usd.Stage.Open(str(out))
    targets = hv.hair_targets(outs)
    frames = hv._times([UsdGeom.Points(p).GetPointsAttr() for p, _ in targets])
    ks = [2 ** i for i in range(int(math.log2(args.max_rays)) + 1)]
    rng = np.random.default_rng(args.seed)
    rows = []
    ref_by_id = {}  # first frame's reference by (hair prim, curveIndex, u bits), for --sweep
    for fi, tc in enumerate(frames):
        t0, c0 = time.perf_counter(), time.process_time()
        sc = gt.GroundTruthScene(inp, tc)
        build, build_cpu = time.perf_counter() - t0, time.process_time() - c0
        ours_all, truth_ref, est = [], [], {k: [] for k in ks}
        trace_s = {k: 0.0 for k in ks}
        trace_cpu = {k: 0.0 for k in ks}
        ref_s, n_total, n_traced = 0.0, 0, 0
        for prim, src in targets:
            p, n, ao, ci, u = hv._read_hair_frame(prim, tc)
            n_total += len(p)
            idx = np.sort(rng.permutation(len(p))[:args.points])
            n_traced += len(idx)
            ex = sc.own_strand(src, ci[idx], u[idx].astype(np.float64))
            sid = np.arange(len(idx), dtype=np.uint64) + np.uint64(fi << 32)
            t0 = time.perf_counter()
            ref, _ = sc.ambient_occlusion(p[idx], n[idx], args.reference_rays, seed=args.seed + 1_000_003,
                                          stream_ids=sid, exclude=ex)
            ref_s += time.perf_counter() - t0
            for k in ks:
                t0, c0 = time.perf_counter(), time.process_time()
                a, _ = sc.ambient_occlusion(p[idx], n[idx], k, seed=args.seed, stream_ids=sid, exclude=ex)
                trace_s[k] += time.perf_counter() - t0
                trace_cpu[k] += time.process_time() - c0
                est[k].append(a)
            ours_all.append(ao[idx])
            truth_ref.append(ref)
            if fi == 0:
                for c, uu, rv in zip(ci[idx], u[idx].view(np.uint32), ref):
                    ref_by_id[(src, int(c), int(uu))] = float(rv)
        ours, ref = np.concatenate(ours_all), np.concatenate(truth_ref)
        ok = np.isfinite(ref) & np.isfinite(ours)
        err_h = float(np.mean(np.abs(ours[ok] - ref[ok])))
        err_k = [float(np.mean(np.abs(np.concatenate(est[k])[ok] - ref[ok]))) for k in ks]
        k_eq = k_at_error(ks, err_k, err_h)
        scale = n_total / max(n_traced, 1)
        emb_k = [build + trace_s[k] * scale for k in ks]
        emb_eq = emb_eq_cpu = None
        if k_eq is not None:
            # Between the bracketing measured Ks, trace time is interpolated (it is ~linear in K).
            emb_eq = build + float(np.interp(math.log2(k_eq), np.log2(ks), [trace_s[k] for k in ks])) * scale
            emb_eq_cpu = build_cpu + float(np.interp(math.log2(k_eq), np.log2(ks), [trace_cpu[k] for k in ks])) * scale
        bf = baked["frames"][fi]
        rows.append({"time": hv._time_value(tc), "n_points": n_total, "n_traced": n_traced,
                     "triangles": sc.n_triangles, "embree_build_seconds": build,
                     "reference_seconds_traced": ref_s, "hairgi_error": err_h, "ks": ks, "embree_error": err_k,
                     "embree_seconds_all_points": emb_k, "k_at_equal_error": k_eq,
                     "embree_seconds_at_equal_error": emb_eq, "embree_cpu_seconds_at_equal_error": emb_eq_cpu,
                     "embree_build_cpu_seconds": build_cpu,
                     "embree_cpu_seconds_all_points": [build_cpu + trace_cpu[k] * scale for k in ks],
                     "hairgi_gi_seconds": bf["gi_seconds"],
                     "hairgi_total_seconds": bf["total_seconds"], "hairgi_cpu_seconds_share": bf["cpu_seconds_share"], "unresolved_rays": sc.n_unresolved,
                     "ours_mean": float(ours[ok].mean()), "reference_mean": float(ref[ok].mean())})
        print(f"frame {rows[-1]['time']}: {n_total} points ({n_traced} traced), {sc.n_triangles} triangles, "
              f"hairgi error {err_h:.4f}, K at equal error {k_eq}", flush=True)

    print()
    print("seconds per frame, all hair points; 'wall' is elapsed, 'CPU' all threads (the machine may be shared)")
    print(f"{'frame':>6} {'points':>7} {'hairgi MAE':>10} {'K equal':>7} {'hairgi GI wall':>14} {'hairgi wall':>11} "
          f"{'hairgi CPU':>10} {'Embree wall':>11} {'Embree CPU':>10}")
    for r in rows:
        k = "n/a" if r["k_at_equal_error"] is None else f"{r['k_at_equal_error']:.1f}"
        fmt = lambda x: "n/a" if x is None else f"{x:.2f}"
        print(f"{r['time']!s:>6} {r['n_points']:>7} {r['hairgi_error']:10.4f} {k:>7} {r['hairgi_gi_seconds']:14.2f} "
              f"{r['hairgi_total_seconds']:11.2f} {fmt(r['hairgi_cpu_seconds_share']):>10} "
              f"{fmt(r['embree_seconds_at_equal_error']):>11} {fmt(r['embree_cpu_seconds_at_equal_error']):>10}")
    if baked["cpu_seconds"] is not None:
        print(f"hairgi bake: {baked['wall_seconds']:.1f} s wall, {baked['cpu_seconds']:.1f} s CPU (all frames, incl. USD I/O); "
              f"Embree: {sum(r['embree_cpu_seconds_at_equal_error'] or float('nan') for r in rows):.1f} s CPU at equal error (all frames)")
    print()
    print("Embree error (MAE vs the %d-ray reference) and time for all points of frame %s:" % (args.reference_rays, rows[0]["time"]))
    for k, e, s, c in zip(rows[0]["ks"], rows[0]["embree_error"], rows[0]["embree_seconds_all_points"],
                          rows[0]["embree_cpu_seconds_all_points"]):
        print(f"  K={k:>4}  MAE {e:.4f}  {s:8.2f} s wall  {c:8.2f} s CPU")
    sweep = []
    for flags in args.sweep:
        extra = flags.split() + ["--frames", f"{rows[0]['time']:g}"] if rows[0]["time"] is not None else flags.split()
        name = "sweep%d" % len(sweep)
        try:
            b = bake(scene, work / f"{name}.usdc", work / f"{name}.report.json", args.threads, extra, args.reuse)
        except subprocess.CalledProcessError as exc:
            sweep.append({"flags": flags, "failed": f"hairgi bake exited {exc.returncode}"})
            continue
        st = Usd.Stage.Open(str(work / f"{name}.usdc"))
        ours, ref = [], []
        for prim, src in hv.hair_targets(st):
            p, n, ao, ci, u = hv._read_hair_frame(prim, frames[0])
            for a, c, uu in zip(ao, ci, u.view(np.uint32)):
                key = (src, int(c), int(uu))
                if key in ref_by_id:
                    ours.append(a)
                    ref.append(ref_by_id[key])
        err = float(np.mean(np.abs(np.array(ours) - np.array(ref)))) if ours else None
        f0 = b["frames"][0]
        sweep.append({"flags": flags, "n_matched": len(ours), "hairgi_error": err, "gi_seconds": f0["gi_seconds"],
                      "total_seconds": f0["total_seconds"], "cpu_seconds": b["cpu_seconds"],
                      "k_at_equal_error": None if err is None else k_at_error(ks, rows[0]["embree_error"], err)})
    if sweep:
        print()
        print(f"hairgi settings on frame {rows[0]['time']} (error vs the same reference, same points by identity):")
        print(f"  {'flags':<28} {'n':>5} {'MAE':>7} {'K equal':>7} {'GI wall s':>9} {'bake CPU s':>10}")
        num = lambda x, f: "n/a" if x is None else format(x, f)
        print(f"  {'(default)':<28} {rows[0]['n_traced']:>5} {num(rows[0]['hairgi_error'], '.4f'):>7} "
              f"{num(rows[0]['k_at_equal_error'], '.1f'):>7} {rows[0]['hairgi_gi_seconds']:9.2f} "
              f"{num(rows[0]['hairgi_cpu_seconds_share'], '.2f'):>10}")
        for sw in sweep:
            if "failed" in sw:
                print(f"  {sw['flags']:<28} {sw['failed']}")
                continue
            print(f"  {sw['flags']:<28} {sw['n_matched']:>5} {num(sw['hairgi_error'], '.4f'):>7} "
                  f"{num(sw['k_at_equal_error'], '.1f'):>7} {sw['gi_seconds']:9.2f} {num(sw['cpu_seconds'], '.2f'):>10}")
    res = {"scene": str(scene), "bake": baked, "frames": rows, "sweep": sweep, "reference_rays": args.reference_rays,
           "points_per_frame": args.points, "seed": args.seed, "threads": args.threads}
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
