"""How well can per-CV values carry the AO along a curve at all?

    .venv/bin/python benches/cv_representability.py INPUT.usd OUTPUT.usd [--curves 150] [--rays 1024] [--json J]

A renderer reads a curve's per-CV ``primvars:ao`` blended by the curve's basis
(``verify --curve-points``). Whatever values the bake writes, what it reads
along a curve is a spline with one control value per CV; if the truth varies
along the curve faster than that, no per-CV values hold it. This bench takes
``--curves`` random valid curves of each hair prim (first frame), traces the
native-curve truth (as ``hairgi verify`` does: about the nearest ``/HairGI``
point's normal, the own strand passed through) at 4 points per CV along each,
fits the best per-CV values to them (least squares through the basis), and
scores, at as many other random points along the same curves, the fitted
values (the best any per-CV values do, up to the truth's own noise, which it
also reports) and the bake's own per-CV values. Deterministic (seeded).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np
from pxr import Usd

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, os.path.join(ROOT, "usd_bridge", "python"))
from hairgi import groundtruth as gt  # noqa: E402
from hairgi import verify as hv  # noqa: E402


def basis_matrix(h, n, u):
    """(len(u), n): what the curve's basis gives each of its n CVs at u."""
    return gt.evaluate_curve(h.ctype, h.basis, h.wrap, np.eye(n), u)[0]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("input")
    ap.add_argument("output")
    ap.add_argument("--curves", type=int, default=150)
    ap.add_argument("--rays", type=int, default=1024)
    ap.add_argument("--per-cv", type=int, default=4, help="truth points per CV to fit to (default 4)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    inp, out = Usd.Stage.Open(a.input), Usd.Stage.Open(a.output)
    backend, _ = hv.resolve_truth("native")
    rng = np.random.default_rng(a.seed)
    result = {"curves": a.curves, "rays": a.rays, "per_cv": a.per_cv, "prims": []}
    for prim, src in hv.hair_targets(out):
        attrs = [hv.UsdGeom.Points(prim).GetPointsAttr()]
        tc = hv._times(attrs)[0]
        scene = hv._scene(backend, inp, tc)
        cloud_p, cloud_n, _, _, _ = hv._read_hair_frame(prim, tc)
        h = scene.hair[src][0]
        counts = np.asarray(h.counts, dtype=np.int64)
        starts = np.concatenate([[0], np.cumsum(counts)])
        ours_cv = hv._primvar_array(out.GetPrimAtPath(src), "ao", tc)
        valid = [c for c in range(len(counts)) if h.cvs_world[c] is not None]
        pick = rng.choice(valid, size=min(a.curves, len(valid)), replace=False)
        fit_err, ours_err, se_all = [], [], []
        ph = hv._hash_text(src)
        for c in pick:
            n = int(counts[c])
            m = a.per_cv * n
            u_fit = (np.arange(m) + 0.5) / m
            u_test = rng.random(m)
            u_all = np.concatenate([u_fit, u_test])
            pos = gt.evaluate_curve(h.ctype, h.basis, h.wrap, h.cvs_world[c], u_all)[0]
            nrm = cloud_n[hv._nearest_rows(cloud_p, pos)]
            curve = np.full(len(u_all), c)
            sid = np.array([int(gt.stream_id(ph, int(c), 3_000_000 + k)) for k in range(len(u_all))], dtype=np.uint64)
            truth, se = scene.ambient_occlusion(pos, nrm, a.rays, seed=a.seed, bias=scene.default_bias,
                                                stream_ids=sid, exclude=scene.own_strand(src, curve, u_all),
                                                reference=scene.strand_tangent(src, curve, u_all))
            b_fit, b_test = basis_matrix(h, n, u_fit), basis_matrix(h, n, u_test)
            coef = np.linalg.lstsq(b_fit, truth[:m], rcond=None)[0]
            fit_err.append(b_test @ coef - truth[m:])
            if ours_cv is not None and len(ours_cv) == counts.sum():
                ours_err.append(b_test @ ours_cv[starts[c]:starts[c + 1]] - truth[m:])
            se_all.append(se[m:])
        fe, se_all = np.concatenate(fit_err), np.concatenate(se_all)
        row = {"prim": src, "time": hv._time_value(tc), "n_points": int(len(fe)),
               "best_per_cv_mae": float(np.abs(fe).mean()), "best_per_cv_rms": float(np.sqrt(np.mean(fe ** 2))),
               "truth_noise_rms": float(np.sqrt(np.mean(se_all ** 2)))}
        if ours_err:
            oe = np.concatenate(ours_err)
            row.update({"ours_mae": float(np.abs(oe).mean()), "ours_bias": float(oe.mean())})
        result["prims"].append(row)
        print(f"{src} t={row['time']}: {len(pick)} curves, {row['n_points']} test points: best per-CV values MAE "
              f"{row['best_per_cv_mae']:.4f} (RMS {row['best_per_cv_rms']:.4f}; truth noise {row['truth_noise_rms']:.4f})"
              + (f"; the bake's MAE {row['ours_mae']:.4f} bias {row['ours_bias']:+.4f}" if ours_err else ""))
        if backend == "native":
            scene.close()
    if a.json:
        with open(a.json, "w", encoding="utf-8") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
