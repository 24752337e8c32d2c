#!/usr/bin/env python
"""The two ground truths of ``hairgi verify`` against each other: Embree's
native round curves (``--truth native``) and triangle tubes through embreex
(``--truth tubes``), at the same sampled points and the same rays.

    .venv/bin/python benches/truth_agreement.py SCENE.usd BAKED.usdc [--samples 300] [--rays 1024] [--json OUT]

Runs :func:`hairgi.verify.verify` once per backend with the same seed (so the
same points, the same directions per point) and prints, per prim and frame:
native − tubes truth (mean, mean |·|, 95th percentile of |·|), and hairgi's MAE
and bias against each. Needs a C compiler (native: the embreex wheel's Embree 4, or libembree-dev) and embreex (tubes).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from pxr import Usd

from hairgi import verify as hv


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scene")
    ap.add_argument("baked")
    ap.add_argument("--samples", type=int, default=300)
    ap.add_argument("--rays", type=int, default=1024)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    inp, out = Usd.Stage.Open(a.scene), Usd.Stage.Open(a.baked)
    runs, points = {}, {}
    for backend in ("native", "tubes"):
        points[backend] = {}
        runs[backend] = hv.verify(inp, out, samples=a.samples, rays=a.rays, seed=a.seed, truth=backend,
                                  per_point=points[backend])
    kinds = {p["prim"]: p["kind"] for p in runs["native"]["prims"]}
    rows = []
    pooled = {}
    for key in sorted(points["native"], key=lambda k: (k[0], k[1] if k[1] is not None else -1e300)):
        idx_n, ours, t_n, _ = points["native"][key]
        idx_t, ours_t, t_t, _ = points["tubes"][key]
        assert np.array_equal(idx_n, idx_t) and np.array_equal(ours, ours_t), key  # the same samples
        ok = np.isfinite(t_n) & np.isfinite(t_t) & np.isfinite(ours)
        d = (t_n - t_t)[ok]
        row = {"prim": key[0], "kind": kinds[key[0]], "time": key[1], "n": int(ok.sum()),
               "truth_native_mean": float(t_n[ok].mean()), "truth_tubes_mean": float(t_t[ok].mean()),
               "diff_mean": float(d.mean()), "diff_mae": float(np.abs(d).mean()),
               "diff_p95": float(np.percentile(np.abs(d), 95)),
               "ours_mae_native": float(np.abs(ours[ok] - t_n[ok]).mean()),
               "ours_bias_native": float((ours[ok] - t_n[ok]).mean()),
               "ours_mae_tubes": float(np.abs(ours[ok] - t_t[ok]).mean()),
               "ours_bias_tubes": float((ours[ok] - t_t[ok]).mean())}
        rows.append(row)
        pooled.setdefault(row["kind"], []).append((ours[ok], t_n[ok], t_t[ok]))
    overall = {}
    for kind, parts in pooled.items():
        o, n, t = (np.concatenate(x) for x in zip(*parts))
        d = n - t
        overall[kind] = {"n": int(len(d)), "diff_mean": float(d.mean()), "diff_mae": float(np.abs(d).mean()),
                         "diff_p95": float(np.percentile(np.abs(d), 95)),
                         "ours_mae_native": float(np.abs(o - n).mean()), "ours_bias_native": float((o - n).mean()),
                         "ours_mae_tubes": float(np.abs(o - t).mean()), "ours_bias_tubes": float((o - t).mean())}
    result = {"scene": a.scene, "baked": a.baked, "samples": a.samples, "rays": a.rays, "seed": a.seed,
              "truth": {b: runs[b]["truth"] for b in runs}, "seconds": {b: runs[b]["seconds"] for b in runs},
              "rows": rows, "overall": overall}
    print(f"{a.scene}: {a.samples} samples/prim/frame, {a.rays} rays; native − tubes truth, and hairgi against each")
    head = (f"{'prim':<32} {'time':>5} {'n':>4} {'Δmean':>8} {'Δ|·|':>7} {'Δp95':>6} "
            f"{'MAE nat':>8} {'bias nat':>9} {'MAE tub':>8} {'bias tub':>9}")
    print(head)
    for r in rows + [dict(prim=f"overall {k}", time=None, **v) for k, v in overall.items()]:
        t = "" if r["time"] is None else f"{r['time']:g}"
        print(f"{r['prim'][-32:]:<32} {t:>5} {r['n']:>4} {r['diff_mean']:+8.4f} {r['diff_mae']:7.4f} {r['diff_p95']:6.3f} "
              f"{r['ours_mae_native']:8.4f} {r['ours_bias_native']:+9.4f} {r['ours_mae_tubes']:8.4f} {r['ours_bias_tubes']:+9.4f}")
    for b in runs:
        t = runs[b]["truth"]
        print(f"truth {b} ({t['embree']}): {t['rays_traced']} rays, scenes {t['build_seconds']:.2f} s, "
              f"tracing {t['trace_seconds']:.2f} s, verify {runs[b]['seconds']:.2f} s")
    if a.json:
        Path(a.json).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
