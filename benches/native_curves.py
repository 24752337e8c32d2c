#!/usr/bin/env python
"""hairgi's hair AO against Embree's native round curves: the ray tracer a
renderer would use, at equal error.

    .venv/bin/python benches/native_curves.py SCENE.usd BAKED.usdc [--report BAKED.report.json]
        [--frame F] [--points 300] [--truth-rays 1024] [--truth tubes|native] [--rays 4,8,16,...] [--json OUT.json]

Needs a C compiler and an Embree (the embreex wheel's Embree 4, else Debian's
libembree-dev, Embree 3.13): the tracer is
``hairgi.native_curves`` (``hairgi verify --truth native``), compiled on first
use into the per-user cache. It builds one scene per frame: every visible
BasisCurves prim as Embree round curves of its own basis (bspline, Catmull-Rom,
Bézier or linear; pinned ends with their phantom points, periodic curves
wrapped; radius per CV from the widths, the same world scale as hairgi) and
every visible Mesh as triangles, then traces occlusion rays.

The rays are ``hairgi.groundtruth``'s: the same cosine directions per
(prim, curve, u) stream and the same origin bias; a receiver's own strand is
passed through on the ring intervals the tubes' window covers.

Measured, at ``--points`` random hair points per prim of the baked frame:
the truth (``hairgi.groundtruth``'s tubes, or with ``--truth native`` the
native curves themselves with an independent seed: tubes cannot be built for
production grooms, ≈ 190M triangles for 12M CVs; ``--truth-rays``), hairgi's error
there, and for each K of ``--rays`` the native tracer's error and its time
for the whole frame: its scene build plus its trace time scaled to every hair
point of the frame (tracing is linear in rays). Prints a table and writes
JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
from pxr import Usd

from hairgi import groundtruth as gt
from hairgi import verify as hv
from hairgi.native_curves import NativeCurvesScene

def _errors(est, truth, ok) -> dict:
    """MAE, RMS, bias and the count of points off by more than 0.3."""
    d = (est - truth)[ok]
    return {"mae": float(np.abs(d).mean()), "rms": float(np.sqrt((d * d).mean())), "bias": float(d.mean()),
            "over_0_3": int((np.abs(d) > 0.3).sum())}


def _at_equal_error(rays: list, metric: str, target: float, our_frame: float) -> dict:
    """The native tracer's rays and frame time at hairgi's error, interpolated
    log-log between the two ray counts that bracket it (error falls as a power
    of the rays); the speed ratio is the native frame over hairgi's."""
    pts = sorted((r["k"], r[metric], r["frame_seconds"]) for r in rays)
    for (k0, e0, f0), (k1, e1, f1) in zip(pts, pts[1:]):
        if e0 >= target >= e1 and e0 > e1 > 0:
            w = np.log(e0 / target) / np.log(e0 / e1)
            k = float(np.exp(np.log(k0) + w * np.log(k1 / k0)))
            frame = float(f0 + (f1 - f0) * (k - k0) / (k1 - k0))
            return {"rays": k, "frame_seconds": frame, "speed_ratio": frame / our_frame}
    return {"rays": None, "frame_seconds": None, "speed_ratio": None}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scene")
    ap.add_argument("baked")
    ap.add_argument("--report", help="the bake's JSON report: its GI and whole-frame seconds go beside the tracer's")
    ap.add_argument("--frame", type=float, default=None, help="frame (default: the first of the bake)")
    ap.add_argument("--points", type=int, default=300)
    ap.add_argument("--truth-rays", type=int, default=1024)
    ap.add_argument("--truth", choices=("tubes", "native"), default="tubes",
                    help="tubes: hairgi.groundtruth; native: the native curves, another seed (production size)")
    ap.add_argument("--rays", default="2,4,8,16,32,64,128,256")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json")
    a = ap.parse_args(argv)

    stage = Usd.Stage.Open(a.scene)
    out = Usd.Stage.Open(a.baked)
    targets = hv.hair_targets(out)
    if not targets:
        raise SystemExit(f"{a.baked}: no hairgi Points prims")
    from pxr import UsdGeom
    times = hv._times([UsdGeom.Points(p).GetPointsAttr() for p, _ in targets])
    tc = times[0] if a.frame is None else Usd.TimeCode(a.frame)
    rng = np.random.default_rng(a.seed)

    t0 = time.perf_counter()
    truth_scene = gt.GroundTruthScene(stage, tc) if a.truth == "tubes" else None
    tube_build = time.perf_counter() - t0 if truth_scene is not None else None
    native = NativeCurvesScene(stage, tc, compact=False)  # the renderer's peer: the faster trace
    rows = {"ours": [], "truth": [], "native": {int(k): [] for k in a.rays.split(",")}}
    n_points_frame = 0
    native_trace = {int(k): 0.0 for k in a.rays.split(",")}
    queried = 0
    for prim, src in targets:
        if (truth_scene is not None and src not in truth_scene.hair) or src not in native.hair:
            continue
        p, n, ao, ci, u = hv._read_hair_frame(prim, tc)
        n_points_frame += len(p)
        idx = np.sort(rng.permutation(len(p))[: a.points])
        ph = hv._hash_text(src)
        sid = np.array([int(gt.stream_id(ph, int(c), int(uu))) for c, uu in zip(ci[idx], u[idx].view(np.uint32))],
                       dtype=np.uint64)
        uu = u[idx].astype(np.float64)
        own = native.own_strand(src, ci[idx], uu)
        if truth_scene is not None:
            tan = truth_scene.strand_tangent(src, ci[idx], uu)
            truth, _ = truth_scene.ambient_occlusion(p[idx], n[idx], a.truth_rays, seed=a.seed, stream_ids=sid,
                                                     exclude=truth_scene.own_strand(src, ci[idx], uu), reference=tan)
        else:
            tan = native.strand_tangent(src, ci[idx], uu)
            truth, _ = native.ambient_occlusion(p[idx], n[idx], a.truth_rays, seed=a.seed, stream_ids=sid,
                                                exclude=own, reference=tan)
        for k in rows["native"]:
            # An independent seed: the native estimate's noise is its own.
            before = native.trace_seconds
            est, _ = native.ambient_occlusion(p[idx], n[idx], k, seed=a.seed + 1, stream_ids=sid, exclude=own,
                                              reference=tan)
            rows["native"][k].append(est)
            native_trace[k] += native.trace_seconds - before
        rows["ours"].append(ao[idx])
        rows["truth"].append(truth)
        queried += len(idx)
    native.close()
    ours = np.concatenate(rows["ours"])
    truth = np.concatenate(rows["truth"])
    ok = np.isfinite(ours) & np.isfinite(truth)
    result = {
        "scene": a.scene, "baked": a.baked, "time": None if tc.IsDefault() else tc.GetValue(),
        "points": int(ok.sum()), "points_in_frame": int(n_points_frame), "truth_rays": a.truth_rays, "truth": a.truth,
        "native": {"segments": native.n_segments, "triangles": native.n_triangles,
                   "build_seconds": native.build_seconds, "threads": os.cpu_count()},
        "tubes_build_seconds": tube_build,
        "hairgi": _errors(ours, truth, ok),
        "rays": [],
    }
    if a.report:
        rep = json.load(open(a.report))
        fr = next((f for f in rep["frame_reports"] if f.get("time") == result["time"]), rep["frame_reports"][0])
        st = {s["stage"]: s["seconds"] for s in fr["stages"]}
        result["hairgi"].update({"gi_seconds": st.get("gi"), "frame_seconds": sum(st.values())})
    for k, ests in rows["native"].items():
        est = np.concatenate(ests)
        per_ray = native_trace[k] / max(queried * k, 1)
        frame = native.build_seconds + per_ray * k * n_points_frame
        result["rays"].append({"k": k, **_errors(est, truth, ok), "trace_rays_per_second": 1.0 / per_ray if per_ray else None,
                               "frame_seconds": frame})
    if "frame_seconds" in result["hairgi"]:
        for m in ("mae", "rms"):
            result["equal_" + m] = _at_equal_error(result["rays"], m, result["hairgi"][m], result["hairgi"]["frame_seconds"])
    print(f"{a.scene} t={result['time']}: {result['points']} points, truth {a.truth_rays} rays ({a.truth}); "
          f"native curves {native.n_segments} segments + {native.n_triangles} triangles, BVH {native.build_seconds:.3f} s")
    h = result["hairgi"]
    print(f"hairgi: MAE {h['mae']:.4f} RMS {h['rms']:.4f} bias {h['bias']:+.4f}, {h['over_0_3']} points off by > 0.3"
          + (f", GI {h['gi_seconds']:.2f} s, frame {h['frame_seconds']:.2f} s" if "gi_seconds" in h else ""))
    print(f"{'rays':>5} {'MAE':>7} {'RMS':>7} {'bias':>8} {'Mrays/s':>8} {'frame s':>8}")
    for r in result["rays"]:
        print(f"{r['k']:>5} {r['mae']:7.4f} {r['rms']:7.4f} {r['bias']:+8.4f} {r['trace_rays_per_second'] / 1e6:8.2f} {r['frame_seconds']:8.3f}")
    for m in ("mae", "rms"):
        e = result.get("equal_" + m)
        if e:
            print(f"at hairgi's {m.upper()}: native ≈ {e['rays']:.0f} rays, {e['frame_seconds']:.2f} s a frame; hairgi / native speed {e['speed_ratio']:.2f}×"
                  if e["rays"] else f"at hairgi's {m.upper()}: outside the rays measured")
    if a.json:
        Path(a.json).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
