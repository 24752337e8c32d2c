#!/usr/bin/env python
"""The native round-curve ground truth at production size: does it build and
trace, how fast, in how much memory.

    .venv/bin/python benches/native_truth_scale.py SCENE.usd [BAKED.usdc] [--points 300] [--rays 1024]
        [--frame F] [--seed 0] [--json OUT]

With BAKED (a layer ``hairgi bake`` wrote, with ``primvars:ao``): runs
``hairgi verify SCENE BAKED --truth native --samples POINTS --rays RAYS`` and
prints its table, then the truth's seconds and the peak RSS.

Without BAKED (e.g. before a bake with GI exists at that size): POINTS random
points on the hair's axes of one frame (curve and u uniform, seeded), each with
a random normal perpendicular to its strand, traced as verify traces them (the
own strand's window passed through, the same rays): the BVH build seconds,
rays per second, the AO's mean, and the peak RSS.

Peak RSS is the process's (``ru_maxrss``): reading the stage, the scene and
the tracing together.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
from pathlib import Path

import numpy as np
from pxr import Usd

from hairgi import groundtruth as gt
from hairgi import native_curves as nc
from hairgi import verify as hv


def peak_rss_mib():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _loadavg():
    try:
        return os.getloadavg()
    except OSError:
        return None


def on_hair(stage, tc, points, rays, seed):
    t0, c0 = time.perf_counter(), time.process_time()
    scene = nc.NativeCurvesScene(stage, tc)
    t_scene, cpu_scene = time.perf_counter() - t0, time.process_time() - c0
    rss_scene = peak_rss_mib()
    rng = np.random.default_rng(seed)
    paths = sorted(scene.hair)
    if not paths:
        raise SystemExit("no visible, valid BasisCurves in the scene")
    # Points spread over the prims in proportion to their curves.
    n_curves = np.array([sum(cv is not None for cv in scene.hair[p][0].cvs_world) for p in paths])
    per_prim = np.bincount(rng.choice(len(paths), size=points, p=n_curves / n_curves.sum()), minlength=len(paths))
    aos, t_trace = [], 0.0
    for path, m in zip(paths, per_prim):
        if m == 0:
            continue
        h = scene.hair[path][0]
        valid = np.array([i for i, cv in enumerate(h.cvs_world) if cv is not None])
        ci = np.sort(rng.choice(valid, size=m))
        u = rng.random(m).astype(np.float32).astype(np.float64)
        pos = np.zeros((m, 3))
        for c in np.unique(ci):
            sel = ci == c
            pos[sel] = gt.evaluate_curve(h.ctype, h.basis, h.wrap, h.cvs_world[c], u[sel])[0]
        tan = scene.strand_tangent(path, ci, u)
        nrm = rng.normal(size=(m, 3))
        nrm -= np.sum(nrm * tan, axis=1, keepdims=True) * tan
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        ph = hv._hash_text(path)
        sid = np.array([int(gt.stream_id(ph, int(c), int(b))) for c, b in zip(ci, u.astype(np.float32).view(np.uint32))],
                       dtype=np.uint64)
        t1 = time.perf_counter()
        ao, _ = scene.ambient_occlusion(pos, nrm, rays, seed=seed, stream_ids=sid,
                                        exclude=scene.own_strand(path, ci, u), reference=tan)
        t_trace += time.perf_counter() - t1
        aos.append(ao)
    ao = np.concatenate(aos)
    result = {
        "mode": "points on the hair", "points": int(len(ao)), "rays": int(rays), "rays_traced": int(scene.n_rays),
        "segments": int(scene.n_segments), "triangles": int(scene.n_triangles), "embree": nc.load().embree_version,
        "scene_seconds": t_scene, "scene_cpu_seconds": cpu_scene, "bvh_seconds": scene.build_seconds,
        "bvh_cpu_seconds": scene.build_cpu_seconds, "trace_seconds": t_trace, "tracer_seconds": scene.trace_seconds,
        "tracer_cpu_seconds": scene.trace_cpu_seconds, "rays_per_second": scene.n_rays / scene.trace_seconds,
        "rays_per_cpu_second": scene.n_rays / scene.trace_cpu_seconds,
        "ao_mean": float(ao.mean()), "peak_rss_mib_after_scene": rss_scene,
    }
    scene.close()
    return result


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scene")
    ap.add_argument("baked", nargs="?")
    ap.add_argument("--points", type=int, default=300)
    ap.add_argument("--rays", type=int, default=1024)
    ap.add_argument("--frame", type=float, help="frame of the points on the hair (default: the stage's start, else default time)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    stage = Usd.Stage.Open(a.scene)
    t_open = time.perf_counter() - t0
    if a.baked:
        r = hv.verify(stage, Usd.Stage.Open(a.baked), samples=a.points, rays=a.rays, seed=a.seed, truth="native")
        print(hv.format_table(r))
        result = {"mode": "hairgi verify", "truth": r["truth"], "scenes": r["scenes"], "overall": r["overall"],
                  "verify_seconds": r["seconds"]}
    else:
        if a.frame is not None:
            tc = Usd.TimeCode(a.frame)
        elif stage.HasAuthoredTimeCodeRange():
            tc = Usd.TimeCode(stage.GetStartTimeCode())
        else:
            tc = Usd.TimeCode.Default()
        result = on_hair(stage, tc, a.points, a.rays, a.seed)
        print(f"{a.scene}: {result['segments']} curve segments + {result['triangles']} triangles "
              f"(Embree {result['embree']}); scene {result['scene_seconds']:.2f} s wall, {result['scene_cpu_seconds']:.2f} s CPU, "
              f"of which BVH {result['bvh_seconds']:.2f} s wall, {result['bvh_cpu_seconds']:.2f} s CPU; "
              f"{result['points']} points x {result['rays']} rays in {result['trace_seconds']:.2f} s "
              f"({result['rays_per_second'] / 1e6:.2f} Mrays/s wall, {result['rays_per_cpu_second'] / 1e6:.2f} Mrays per CPU s); "
              f"AO mean {result['ao_mean']:.3f}")
    result.update({"scene": a.scene, "baked": a.baked, "open_seconds": t_open, "peak_rss_mib": peak_rss_mib(),
                   "loadavg": _loadavg(), "cpus": os.cpu_count()})
    print(f"stage open {t_open:.2f} s; peak RSS {result['peak_rss_mib']:.0f} MiB; load average {result['loadavg']}")
    if a.json:
        Path(a.json).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
