#!/usr/bin/env python
"""AO error against run time over hairgi's accuracy/time knobs, and Embree's rays.

    nice .venv/bin/python benches/error_vs_time.py [--curves 1500] [--points 2000] [--rays 4096]
        [--workdir DIR] [--json docs/error-vs-time.json] [--svg docs/error-vs-time.svg] [--only NAME ...]

One frame of the example groom (examples/make_groom.py --curves C --frames 1)
is baked once per setting, in this process (``hairgi.bake``): the defaults, then
one knob at a time around them (curve fraction, pixels per point, filter radius
R, eval spacing, neighbour fraction, fade distance, max solid angle,
micro-buffer resolution, the hair model, dropped points occluding, the near
field), then a few combined settings. For each: the report's
wall seconds per stage, the process CPU seconds of the bake (all threads,
``time.process_time``; less sensitive than wall to a shared machine) and the AO
error at the SAME query points for every setting:

- Query points: ``--points`` hair points drawn (seed ``--seed``) from the
  default bake, with their position, normal and identity (curveIndex, u).
- Truth: Embree AO at them (hairgi.groundtruth, as ``hairgi verify``: every
  curve as a tube, own strand excluded, rays about the point's normal), with
  ``--rays`` rays split in two independent halves; the reference is their mean,
  and the MAE against either half alone shows the ray noise.
- The error of a setting (``error``, plotted) is at its OWN points, as
  ``hairgi verify`` measures it: the query identities the setting kept
  (same curveIndex, u), topped up with random other points of it to the same
  count; where position and normal are unchanged the truth is the default's
  (paired), elsewhere it is traced with the same rays per identity.
- Secondary (``lookup_error``): at the default's query points exactly, ours is
  the AO of the setting's point with the same identity, else of its nearest
  point of the same prim (what a nearest-point lookup returns).
- ``indirect`` (colour bleeding): at the first ``--indirect-points`` of the
  setting's own points, ours against the ray-traced one bounce
  (hairgi.bounce, as ``hairgi verify``: ``--indirect-rays`` cosine rays, each
  hit lit by the scene's lights with shadow rays), scored on the mean of
  R, G, B: relative MAE and bias (÷ the truth's mean), in ``indirect_error``.
- Embree alternative: AO with K = 1, 2, ..., ``--max-embree-rays`` rays
  (independent of the reference) at the same queries; its time for the frame is
  the scene build plus the trace time scaled to all the default bake's hair
  points (tracing is linear in points). The K at which its error equals a
  setting's is log-log interpolated (benches/embree_vs_hairgi.py's k_at_error).

Writes every number as JSON and the plot as a hand-written SVG (CPU seconds on
x, log scale; MAE on y; Pareto front of the hairgi settings as a line; the
defaults marked; Embree's K curve). ``--only`` runs a subset (names as in the
JSON), for a quick look; the written files then hold that subset only.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benches"))

from embree_vs_hairgi import k_at_error  # noqa: E402

# name -> (knob, value label, params patch); values relative to derived defaults use "xR" / "xF".
ONE_AT_A_TIME = [
    ("curve_fraction", [0.05, 0.1, 0.3]),
    ("pixels_per_point", [1.5, 6.0, 12.0]),
    ("radius", ["x0.5", "x2"]),
    ("eval_spacing", [0.0, 0.125, 0.5]),
    ("neighbour_fraction", [0.25, 0.5]),
    ("fade_distance", ["x0.5", "x2"]),
    ("max_solid_angle", [0.02, 0.1, 0.2]),
    ("microbuffer", [8, 16, 32]),
    ("hair", ["discs"]),
    ("occlude_dropped", [False]),
    ("near_field", [False]),
]
COMBINED = [
    ("fast", {"curve_fraction": 0.1, "pixels_per_point": 6.0, "max_solid_angle": 0.1, "microbuffer": 8}),
    ("fast_gi", {"max_solid_angle": 0.2, "microbuffer": 8}),
    ("dense_fast_gi", {"curve_fraction": 0.3, "max_solid_angle": 0.2, "microbuffer": 8}),
    ("fine", {"curve_fraction": 0.3, "pixels_per_point": 1.5, "max_solid_angle": 0.02, "microbuffer": 32}),
]
KNOB_PATH = {
    "curve_fraction": ("bake", "curve_fraction"),
    "pixels_per_point": ("bake", "pixels_per_point"),
    "radius": ("filter", "radius"),
    "eval_spacing": ("filter", "eval_spacing"),
    "neighbour_fraction": ("filter", "neighbour_fraction"),
    "fade_distance": ("fade", "distance"),
    "max_solid_angle": ("gi", "max_solid_angle"),
    "microbuffer": ("gi", "resolution"),
    "hair": ("gi", "hair"),
    "occlude_dropped": ("gi", "occlude_dropped"),
    "near_field": ("gi", "near_field"),
}


def _params(knobs, derived):
    params = {}
    for knob, value in knobs.items():
        section, key = KNOB_PATH[knob]
        if isinstance(value, str) and value.startswith("x"):
            value = float(value[1:]) * derived[knob]
        params.setdefault(section, {})[key] = value
    return params


def settings():
    out = [("default", {})]
    for knob, values in ONE_AT_A_TIME:
        out += [(f"{knob}={v}", {knob: v}) for v in values]
    out += [(f"combined:{name}", knobs) for name, knobs in COMBINED]
    # The defaults again at the end: how far the timing moves on this machine.
    out.append(("default (again)", {}))
    return out


def bake_one(hairgi, stage, out_path, params, threads, reuse=False):
    """Bakes one setting to ``out_path``; the timings go to ``out_path``.json
    too, and with ``reuse`` an existing pair baked with the same params is read back."""
    side = Path(str(out_path) + ".json")
    if reuse and side.exists() and Path(out_path).exists():
        old = json.loads(side.read_text())
        if old.get("asked") == params:
            return old["row"]
    row = _bake_one(hairgi, stage, out_path, params, threads)
    side.write_text(json.dumps({"asked": params, "row": row}))
    return row


def _bake_one(hairgi, stage, out_path, params, threads):
    gc.collect()
    c0, t0 = time.process_time(), time.perf_counter()
    res = hairgi.bake(stage, str(out_path), params=params, threads=threads, progress=False)
    cpu, wall = time.process_time() - c0, time.perf_counter() - t0
    rep = res.report
    f0 = rep["frame_reports"][0]
    stages = {}
    for s in f0["stages"]:
        stages[s["stage"]] = stages.get(s["stage"], 0.0) + s["seconds"]
    stats = {s["stage"]: s.get("stats") for s in f0["stages"]}
    n_points = sum(s["n_out"] for s in f0["stages"] if s["stage"] == "write")
    return {"params": rep["params"], "cpu_seconds": cpu, "wall_seconds": wall, "report_seconds": rep["seconds"],
            "plan_read_seconds": rep["plan"]["read_seconds"], "stage_seconds": stages, "n_points": int(n_points),
            "filter_radius": (stats.get("filter") or {}).get("radius"),
            "fade_distance": (stats.get("fade") or {}).get("distance")}


def read_points(hv, out_path, tc):
    from pxr import Usd

    st = Usd.Stage.Open(str(out_path))
    by_src = {}
    for prim, src in hv.hair_targets(st):
        p, n, ao, ci, u = hv._read_hair_frame(prim, tc)
        ind = hv._primvar_array(prim, "indirect", tc, (3,))
        by_src[src] = {"p": p, "n": n, "ao": ao, "ci": ci, "u": u,
                       "ind": ind if ind is not None and len(ind) == len(p) else np.full((len(p), 3), np.nan)}
    return by_src


def lookup(points, queries):
    """AO at each query: same (curveIndex, u bits) if present, else the nearest point of the same prim."""
    ao = np.full(len(queries["ci"]), np.nan)
    exact = np.zeros(len(ao), dtype=bool)
    dist = np.zeros(len(ao))
    for src in np.unique(queries["src"]):
        sel = np.nonzero(queries["src"] == src)[0]
        pts = points.get(str(src))
        if pts is None or len(pts["p"]) == 0:
            continue
        keys = {(int(c), int(u)): i for i, (c, u) in enumerate(zip(pts["ci"], pts["u"].view(np.uint32)))}
        for j in sel:
            i = keys.get((int(queries["ci"][j]), int(queries["ubits"][j])))
            if i is not None:
                ao[j], exact[j] = pts["ao"][i], True
        miss = sel[~exact[sel]]
        for a in range(0, len(miss), 256):
            m = miss[a:a + 256]
            d2 = ((queries["p"][m, None, :] - pts["p"][None, :, :]) ** 2).sum(axis=2)
            nearest = d2.argmin(axis=1)
            ao[m] = pts["ao"][nearest]
            dist[m] = np.sqrt(d2[np.arange(len(m)), nearest])
    return ao, exact, dist


def error_stats(ours, ref, halves, ref_default_err=None):
    """MAE, RMS, p95, bias, the MAE's standard error over points (``mae_se``), the
    MAE against either half of the reference; with the default's per-point
    errors, the paired difference of MAE to the default and its standard error."""
    ok = np.isfinite(ours) & np.isfinite(ref)
    if ref_default_err is not None:
        ok &= np.isfinite(ref_default_err)
    e = ours[ok] - ref[ok]
    out = {"n": int(ok.sum()), "mae": float(np.abs(e).mean()), "rms": float(np.sqrt((e * e).mean())),
           "p95": float(np.percentile(np.abs(e), 95)), "bias": float(e.mean()), "ours_mean": float(ours[ok].mean()),
           "mae_half_a": float(np.abs(ours[ok] - halves[0][ok]).mean()),
           "mae_half_b": float(np.abs(ours[ok] - halves[1][ok]).mean()),
           "mae_se": float(np.abs(e).std(ddof=1) / math.sqrt(len(e)))}
    if ref_default_err is not None:
        # Paired standard error of (this MAE - the default's MAE) over the query points.
        d = np.abs(e) - np.abs(ref_default_err[ok])
        out["mae_minus_default"] = float(d.mean())
        out["mae_minus_default_se"] = float(d.std(ddof=1) / math.sqrt(len(d)))
    return out, e


#: The error the plot, the Pareto front and the defaults' choice use.
METRIC = "hairwide_error"


def pareto(rows):
    """Indices of the rows no other row beats on both CPU seconds and hair-wide MAE."""
    front = []
    for i, r in enumerate(rows):
        dominated = any((o["cpu_seconds"] <= r["cpu_seconds"] and o[METRIC]["mae"] <= r[METRIC]["mae"]
                         and (o["cpu_seconds"] < r["cpu_seconds"] or o[METRIC]["mae"] < r[METRIC]["mae"]))
                        for j, o in enumerate(rows) if j != i)
        if not dominated:
            front.append(i)
    return sorted(front, key=lambda i: rows[i]["cpu_seconds"])


# ------------------------------------------------------------------ SVG


def _esc(s):
    return str(s).replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


def write_svg(path, rows, front, embree, title):
    W, H, L, R, T, B = 960, 640, 80, 30, 50, 70
    embree = [{"k": e["k"], "cpu_seconds": e["cpu_seconds_hairwide"], "mae": e["mae_hairwide"]} for e in embree]
    xs = [r["cpu_seconds"] for r in rows] + [e["cpu_seconds"] for e in embree]
    ys = [r[METRIC]["mae"] for r in rows] + [e["mae"] for e in embree]
    x0, x1 = math.log10(min(xs) / 1.2), math.log10(max(xs) * 1.2)
    y0, y1 = 0.0, max(ys) * 1.08

    def px(x):
        return L + (math.log10(x) - x0) / (x1 - x0) * (W - L - R)

    def py(y):
        return H - B - (y - y0) / (y1 - y0) * (H - T - B)

    o = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" viewBox="0 0 {W} {H}" '
         f'font-family="sans-serif" font-size="11">',
         f'<rect width="{W}" height="{H}" fill="white"/>',
         f'<text x="{W / 2}" y="22" text-anchor="middle" font-size="14">{_esc(title)}</text>']
    # Axes and ticks.
    o.append(f'<line x1="{L}" y1="{H - B}" x2="{W - R}" y2="{H - B}" stroke="black"/>')
    o.append(f'<line x1="{L}" y1="{T}" x2="{L}" y2="{H - B}" stroke="black"/>')
    for e in range(math.floor(x0), math.ceil(x1) + 1):
        for m in ((1, 2, 5) if x1 - x0 > 1.5 else (1, 1.5, 2, 3, 4, 5, 6, 7, 8, 9)):
            v = m * 10 ** e
            if x0 <= math.log10(v) <= x1:
                X = px(v)
                o.append(f'<line x1="{X:.1f}" y1="{T}" x2="{X:.1f}" y2="{H - B}" stroke="#ddd"/>')
                o.append(f'<text x="{X:.1f}" y="{H - B + 16}" text-anchor="middle">{v:g}</text>')
    step = 10 ** math.floor(math.log10(y1 / 5))
    step *= 2 if y1 / step > 10 else 1
    v = 0.0
    while v <= y1:
        Y = py(v)
        o.append(f'<line x1="{L}" y1="{Y:.1f}" x2="{W - R}" y2="{Y:.1f}" stroke="#ddd"/>')
        o.append(f'<text x="{L - 6}" y="{Y + 4:.1f}" text-anchor="end">{v:.3g}</text>')
        v += step
    o.append(f'<text x="{(L + W - R) / 2}" y="{H - 30}" text-anchor="middle" font-size="12">'
             f'CPU seconds for the frame (all threads, log scale)</text>')
    o.append(f'<text x="18" y="{(T + H - B) / 2}" text-anchor="middle" font-size="12" '
             f'transform="rotate(-90 18 {(T + H - B) / 2})">hair-wide AO mean absolute error vs Embree reference</text>')
    # Embree's K curve.
    pts = " ".join(f"{px(e['cpu_seconds']):.1f},{py(e['mae']):.1f}" for e in embree)
    o.append(f'<polyline points="{pts}" fill="none" stroke="#c33" stroke-width="1.5"/>')
    for e in embree:
        X, Y = px(e["cpu_seconds"]), py(e["mae"])
        o.append(f'<rect x="{X - 3:.1f}" y="{Y - 3:.1f}" width="6" height="6" fill="#c33"/>')
        o.append(f'<text x="{X + 5:.1f}" y="{Y - 5:.1f}" fill="#c33">K={e["k"]}</text>')
    # hairgi: Pareto front, points, labels.
    pts = " ".join(f"{px(rows[i]['cpu_seconds']):.1f},{py(rows[i][METRIC]['mae']):.1f}" for i in front)
    o.append(f'<polyline points="{pts}" fill="none" stroke="#2a6" stroke-width="2" stroke-dasharray="6,3"/>')
    for i, r in enumerate(rows):
        X, Y = px(r["cpu_seconds"]), py(r[METRIC]["mae"])
        if r["name"] == "default":
            o.append(f'<circle cx="{X:.1f}" cy="{Y:.1f}" r="7" fill="none" stroke="black" stroke-width="2"/>')
            o.append(f'<circle cx="{X:.1f}" cy="{Y:.1f}" r="3" fill="black"/>')
        else:
            o.append(f'<circle cx="{X:.1f}" cy="{Y:.1f}" r="3.5" fill="{"#2a6" if i in front else "#36c"}"/>')
        o.append(f'<text x="{X + 6:.1f}" y="{Y + 12:.1f}" fill="#333" font-size="9">{_esc(r["name"])}</text>')
    # Legend.
    lx, ly = W - R - 270, T + 10
    o += [f'<rect x="{lx - 8}" y="{ly - 12}" width="270" height="74" fill="white" stroke="#999"/>',
          f'<circle cx="{lx}" cy="{ly}" r="3.5" fill="#36c"/><text x="{lx + 10}" y="{ly + 4}">hairgi setting</text>',
          f'<circle cx="{lx}" cy="{ly + 16}" r="7" fill="none" stroke="black" stroke-width="2"/>'
          f'<text x="{lx + 10}" y="{ly + 20}">hairgi defaults</text>',
          f'<line x1="{lx - 6}" y1="{ly + 32}" x2="{lx + 6}" y2="{ly + 32}" stroke="#2a6" stroke-width="2" '
          f'stroke-dasharray="6,3"/><text x="{lx + 10}" y="{ly + 36}">Pareto front of the hairgi settings</text>',
          f'<rect x="{lx - 3}" y="{ly + 45}" width="6" height="6" fill="#c33"/>'
          f'<text x="{lx + 10}" y="{ly + 52}">Embree AO at the default bake points, K rays</text>']
    o.append("</svg>")
    tmp = f"{path}.tmp-{os.getpid()}"
    Path(tmp).write_text("\n".join(o) + "\n")
    os.replace(tmp, path)


def markdown_table(res):
    """The settings as a markdown table (docs/error-vs-time.md)."""
    head = ("| setting | hair points | hair-wide MAE (Δ to default ± SE) | own-point MAE ± SE | own-point bias "
            "| indirect rel. MAE / rel. bias | CPU s | wall s | bake "
            "| filter+normals | fade | gi | Embree K at equal hair-wide MAE (CPU s) | Embree K at equal own-point MAE (CPU s) "
            "| Pareto |")
    out = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in res["settings"]:
        if "failed" in r:
            out.append(f"| {r['name']} | failed: {r['failed']} |" + " |" * (head.count("|") - 3))
            continue
        st, e, hw = r["stage_seconds"], r["error"], r[METRIC]

        def keq(k, c):
            return "—" if k is None else f"{k:.1f} ({c:.2f})"

        delta = (f" ({hw['mae_minus_default']:+.4f} ± {hw['mae_minus_default_se']:.4f})"
                 if "mae_minus_default" in hw else "")
        ie = r.get("indirect_error") or {}
        ind = ("—" if ie.get("rel_mae") is None else
               f"{100 * ie['rel_mae']:.1f} % / {100 * ie['rel_bias']:+.1f} %")
        out.append(f"| {r['name']} | {r['n_points']} | {hw['mae']:.4f}{delta} | {e['mae']:.4f} ± {e['mae_se']:.4f} | "
                   f"{e['bias']:+.4f} | {ind} | {r['cpu_seconds']:.1f} | {r['wall_seconds']:.1f} | "
                   f"{st.get('bake', 0):.2f} | {st.get('filter', 0) + st.get('normals', 0):.2f} | {st.get('fade', 0):.2f} | "
                   f"{st.get('gi', 0):.1f} | {keq(hw['embree_k_at_equal_error'], hw['embree_cpu_seconds_at_equal_error'])} | "
                   f"{keq(r['embree_k_at_equal_error'], r['embree_cpu_seconds_at_equal_error'])} | "
                   f"{'yes' if r.get('on_pareto_front') else ''} |")
    return "\n".join(out)


# ------------------------------------------------------------------ main


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--curves", type=int, default=1500, help="example groom curves (default: 1500)")
    ap.add_argument("--points", type=int, default=2000, help="query points (default: 2000)")
    ap.add_argument("--rays", type=int, default=4096, help="rays of the reference, two halves (default: 4096)")
    ap.add_argument("--max-embree-rays", type=int, default=512, help="largest K of the Embree curve (default: 512)")
    ap.add_argument("--indirect-points", type=int, default=500,
                    help="own points per setting whose indirect is scored (default: 500; 0: no indirect column)")
    ap.add_argument("--indirect-rays", type=int, default=512, help="rays of the indirect truth (default: 512)")
    ap.add_argument("--threads", type=int, default=0, help="hairgi bake threads (default: 0 = all cores)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workdir", help="scene and bakes go here (default: a temporary folder)")
    ap.add_argument("--json", default=str(ROOT / "docs" / "error-vs-time.json"))
    ap.add_argument("--svg", default=str(ROOT / "docs" / "error-vs-time.svg"))
    ap.add_argument("--reuse", action="store_true", help="reuse bakes (and their timings) already in --workdir")
    ap.add_argument("--only", nargs="*", help="run only these settings (the default always runs)")
    ap.add_argument("--table-from", metavar="JSON", help="only print the markdown table of an earlier run's JSON")
    args = ap.parse_args(argv)
    if args.table_from:
        print(markdown_table(json.loads(Path(args.table_from).read_text())))
        return 0

    import hairgi
    from hairgi import bounce
    from hairgi import groundtruth as gt
    from hairgi import verify as hv
    from pxr import Usd, UsdGeom

    t_start = time.perf_counter()
    work = Path(args.workdir or tempfile.mkdtemp(prefix="hairgi_evt_"))
    work.mkdir(parents=True, exist_ok=True)
    scene = work / f"groom_{args.curves}.usdc"
    if not scene.exists():
        subprocess.run([sys.executable, str(ROOT / "examples" / "make_groom.py"), str(scene), "--curves",
                        str(args.curves), "--frames", "1"], check=True)
    stage = Usd.Stage.Open(str(scene))
    todo = settings()
    if args.only:
        todo = [s for s in todo if s[0] == "default" or s[0] in args.only]

    # A warm-up bake (first-call costs: plugin loading, the input's composition
    # caches), not timed; then the default bake: the query points and the
    # derived R / fade distance come from it.
    print("bake warm-up", flush=True)
    warmup = bake_one(hairgi, stage, work / "warmup.usdc", {}, args.threads, args.reuse)
    print("bake default", flush=True)
    default = bake_one(hairgi, stage, work / "default.usdc", {}, args.threads, args.reuse)
    derived = {"radius": default["filter_radius"], "fade_distance": default["fade_distance"]}
    outs = Usd.Stage.Open(str(work / "default.usdc"))
    frame = hv._times([UsdGeom.Points(p).GetPointsAttr() for p, _ in hv.hair_targets(outs)])[0]
    pts0 = read_points(hv, work / "default.usdc", frame)
    n_total = sum(len(v["p"]) for v in pts0.values())
    rng = np.random.default_rng(args.seed)
    q = {"src": [], "ci": [], "u": [], "p": [], "n": []}
    for src, v in pts0.items():
        take = max(1, round(args.points * len(v["p"]) / n_total))
        idx = np.sort(rng.permutation(len(v["p"]))[:take])
        q["src"] += [src] * len(idx)
        q["ci"].append(v["ci"][idx])
        q["u"].append(v["u"][idx])
        q["p"].append(v["p"][idx])
        q["n"].append(v["n"][idx])
    q = {k: (np.array(val) if k == "src" else np.concatenate(val)) for k, val in q.items()}
    q["ubits"] = q["u"].view(np.uint32)
    n_q = len(q["ci"])

    # Ground truth and the Embree curve at the queries.
    print(f"ground truth: {n_q} points x {args.rays} rays", flush=True)
    c0, t0 = time.process_time(), time.perf_counter()
    sc = gt.GroundTruthScene(stage, frame)
    build_cpu, build_wall = time.process_time() - c0, time.perf_counter() - t0

    def trace(k, seed, at=None):
        at = q if at is None else at
        ao = np.full(len(at["ci"]), np.nan)
        for src in np.unique(at["src"]):
            sel = np.nonzero(at["src"] == src)[0]
            ph = hv._hash_text(str(src))
            sid = np.array([int(gt.stream_id(ph, int(c), int(u))) for c, u in zip(at["ci"][sel], at["ubits"][sel])],
                           dtype=np.uint64)
            u64 = at["u"][sel].astype(np.float64)
            ex = sc.own_strand(str(src), at["ci"][sel], u64)
            tan = sc.strand_tangent(str(src), at["ci"][sel], u64)
            ao[sel], _ = sc.ambient_occlusion(at["p"][sel], at["n"][sel], k, seed=seed, stream_ids=sid, exclude=ex,
                                              reference=tan)
        return ao

    half = args.rays // 2
    c0 = time.process_time()
    seeds = (args.seed + 1_000_003, args.seed + 2_000_003)
    halves = (trace(half, seeds[0]), trace(half, seeds[1]))
    ref_cpu = time.process_time() - c0
    ref = 0.5 * (halves[0] + halves[1])
    ref_noise = float(np.sqrt(np.nanmean(ref * (1 - ref) / (2 * half))))
    embree = []
    k = 1
    while k <= args.max_embree_rays:
        c0, t0 = time.process_time(), time.perf_counter()
        a = trace(k, args.seed)
        cpu, wall = time.process_time() - c0, time.perf_counter() - t0
        ok = np.isfinite(a) & np.isfinite(ref)
        scale = n_total / n_q
        embree.append({"k": k, "mae": float(np.abs(a[ok] - ref[ok]).mean()),
                       "cpu_seconds": build_cpu + cpu * scale, "wall_seconds": build_wall + wall * scale,
                       "trace_cpu_seconds_queries": cpu})
        print(f"  Embree K={k}: MAE {embree[-1]['mae']:.4f}, {embree[-1]['cpu_seconds']:.2f} CPU s", flush=True)
        k *= 2
    # Hair-wide queries: fixed positions on ALL curves of the input (uniform
    # curve, uniform u), the same for every setting. A setting's AO there is its
    # nearest point's (same prim) and so is the normal the truth is traced
    # about; the rays per query are fixed (stream id from its curve and u).
    rng3 = np.random.default_rng(args.seed + 2)
    valid = {src: [c for c, cv in enumerate(sc.hair[src][0].cvs_world) if cv is not None] for src in sorted(pts0)}
    n_valid = sum(len(v) for v in valid.values())
    hw = {"src": [], "ci": [], "u": [], "p": []}
    for src, cs in valid.items():
        h = sc.hair[src][0]
        m = max(1, round(args.points * len(cs) / n_valid))
        for c, u in zip(rng3.choice(cs, m), rng3.uniform(0, 1, m).astype(np.float32)):
            pos, _ = gt.evaluate_curve(h.ctype, h.basis, h.wrap, h.cvs_world[c], [float(u)])
            hw["src"].append(src), hw["ci"].append(int(c)), hw["u"].append(u), hw["p"].append(pos[0])
    hw = {k: np.array(v) for k, v in hw.items()}
    hw["u"] = hw["u"].astype(np.float32)
    hw["ubits"] = hw["u"].view(np.uint32)
    hw_cache = {}

    def nearest(pts):
        ao, nrm, idx = np.full(len(hw["ci"]), np.nan), np.zeros((len(hw["ci"]), 3)), np.full(len(hw["ci"]), -1)
        for src in np.unique(hw["src"]):
            sel = np.nonzero(hw["src"] == src)[0]
            v = pts.get(str(src))
            if v is None or len(v["p"]) == 0:
                continue
            for a in range(0, len(sel), 256):
                m = sel[a:a + 256]
                i = ((hw["p"][m, None, :] - v["p"][None, :, :]) ** 2).sum(axis=2).argmin(axis=1)
                ao[m], nrm[m], idx[m] = v["ao"][i], v["n"][i], i
        return ao, nrm, idx

    def hairwide(pts):
        ao, nrm, idx = nearest(pts)
        h = np.full((2, len(ao)), np.nan)
        todo_idx = []
        for j in range(len(ao)):
            hit = hw_cache.get((j, nrm[j].tobytes()))
            if hit is None:
                todo_idx.append(j)
            else:
                h[:, j] = hit
        if todo_idx:
            sub = {k: v[todo_idx] for k, v in hw.items()}
            sub["n"] = nrm[todo_idx]
            for side in (0, 1):
                h[side, todo_idx] = trace(half, seeds[side], sub)
            for j in todo_idx:
                hw_cache[(j, nrm[j].tobytes())] = (h[0, j], h[1, j])
        return ao, (h[0], h[1]), idx

    # Embree in hairgi's place: K rays at the default's points, looked up the same way.
    hw_def_ao, hw_def_halves, hw_def_idx = hairwide(pts0)
    hw_def_ref = 0.5 * (hw_def_halves[0] + hw_def_halves[1])
    for e in embree:
        ao_k = np.full(len(hw_def_idx), np.nan)
        n_traced_hw = 0
        for src in np.unique(hw["src"]):
            sel = np.nonzero(hw["src"] == src)[0]
            v = pts0[str(src)]
            uniq = np.unique(hw_def_idx[sel])
            at = {"src": np.array([src] * len(uniq)), "ci": v["ci"][uniq], "u": v["u"][uniq], "p": v["p"][uniq],
                  "n": v["n"][uniq]}
            at["ubits"] = at["u"].view(np.uint32)
            c0 = time.process_time()
            a = trace(e["k"], args.seed, at)
            e.setdefault("trace_cpu_seconds_hairwide", 0.0)
            e["trace_cpu_seconds_hairwide"] += time.process_time() - c0
            n_traced_hw += len(uniq)
            ao_k[sel] = a[np.searchsorted(uniq, hw_def_idx[sel])]
        ok = np.isfinite(ao_k) & np.isfinite(hw_def_ref)
        e["mae_hairwide"] = float(np.abs(ao_k[ok] - hw_def_ref[ok]).mean())
        e["cpu_seconds_hairwide"] = build_cpu + e["trace_cpu_seconds_hairwide"] * n_total / n_traced_hw
        print(f"  Embree K={e['k']} at the default's points, looked up: hair-wide MAE {e['mae_hairwide']:.4f}, "
              f"{e['cpu_seconds_hairwide']:.2f} CPU s", flush=True)

    ks = [e["k"] for e in embree]
    e_mae = [e["mae"] for e in embree]

    def embree_at(err):
        kk = k_at_error(ks, e_mae, err)
        if kk is None:
            return None, None, None
        lk = math.log2(kk)
        trace_cpu = float(np.interp(lk, np.log2(ks), [e["trace_cpu_seconds_queries"] for e in embree]))
        wall = float(np.interp(lk, np.log2(ks), [e["wall_seconds"] for e in embree]))
        return kk, build_cpu + trace_cpu * n_total / n_q, wall

    # Truth already traced, by (prim, curveIndex, u bits, position, normal):
    # a setting that keeps a query point unchanged reuses it (paired).
    cache = {}
    for j in range(n_q):
        cache[(str(q["src"][j]), int(q["ci"][j]), int(q["ubits"][j]), q["p"][j].tobytes(), q["n"][j].tobytes())] = \
            (halves[0][j], halves[1][j])
    qkeys = {(str(q["src"][j]), int(q["ci"][j]), int(q["ubits"][j])) for j in range(n_q)}

    def own_points(pts):
        """``n_q`` of the setting's own points: the query identities it kept,
        topped up at random (seeded); their truth from the cache or traced."""
        rows_ = [(src, i) for src, v in pts.items() for i in range(len(v["p"]))]
        keep = [r for r in rows_ if (r[0], int(pts[r[0]]["ci"][r[1]]), int(pts[r[0]]["u"][r[1]:r[1] + 1].view(np.uint32)[0])) in qkeys]
        keep_set = set(keep)
        rest = [r for r in rows_ if r not in keep_set]
        rng2 = np.random.default_rng(args.seed + 1)
        extra = [rest[i] for i in rng2.permutation(len(rest))[:max(0, n_q - len(keep))]]
        chosen = keep + extra
        at = {"src": np.array([c[0] for c in chosen])}
        for key in ("ci", "u", "p", "n", "ao", "ind"):
            at[key] = np.array([pts[src][key][i] for src, i in chosen])
        at["ubits"] = at["u"].view(np.uint32)
        h = np.full((2, len(chosen)), np.nan)
        todo_idx = []
        for j in range(len(chosen)):
            hit = cache.get((str(at["src"][j]), int(at["ci"][j]), int(at["ubits"][j]), at["p"][j].tobytes(),
                             at["n"][j].tobytes()))
            if hit is None:
                todo_idx.append(j)
            else:
                h[:, j] = hit
        if todo_idx:
            sub = {k: v[todo_idx] for k, v in at.items()}
            for side in (0, 1):
                h[side, todo_idx] = trace(half, seeds[side], sub)
        return at["ao"], (h[0], h[1]), len(chosen) - len(todo_idx), at

    lights = bounce.read_lights(stage, frame) if args.indirect_points > 0 else []
    ind_cache = {}

    def indirect_error(at):
        """``indirect`` of the first ``--indirect-points`` of ``at`` (own points)
        against the one-bounce truth, traced once per (identity, position, normal)."""
        m = min(args.indirect_points, len(at["ci"]))
        if m == 0 or not lights:
            return None
        truth = np.full((m, 3), np.nan)
        todo_idx = []
        keys = [(str(at["src"][j]), int(at["ci"][j]), int(at["ubits"][j]), at["p"][j].tobytes(), at["n"][j].tobytes())
                for j in range(m)]
        for j, key in enumerate(keys):
            if key in ind_cache:
                truth[j] = ind_cache[key]
            else:
                todo_idx.append(j)
        for src in np.unique(at["src"][todo_idx]) if todo_idx else []:
            sel = np.array([j for j in todo_idx if at["src"][j] == src])
            ph = hv._hash_text(str(src))
            sid = np.array([int(gt.stream_id(ph, int(c), int(u))) for c, u in zip(at["ci"][sel], at["ubits"][sel])],
                           dtype=np.uint64)
            u64 = at["u"][sel].astype(np.float64)
            truth[sel], _ = bounce.indirect(sc, lights, at["p"][sel], at["n"][sel], args.indirect_rays, seed=args.seed,
                                            stream_ids=sid, exclude=sc.own_strand(str(src), at["ci"][sel], u64),
                                            reference=sc.strand_tangent(str(src), at["ci"][sel], u64))
            for j in sel:
                ind_cache[keys[j]] = truth[j]
        ours = at["ind"][:m].mean(axis=1)
        t = truth.mean(axis=1)
        ok = np.isfinite(ours) & np.isfinite(t)
        if not ok.any():
            return None
        e = ours[ok] - t[ok]
        tm = float(t[ok].mean())
        return {"n": int(ok.sum()), "rays": args.indirect_rays, "mae": float(np.abs(e).mean()), "bias": float(e.mean()),
                "ours_mean": float(ours[ok].mean()), "truth_mean": tm,
                "rel_mae": float(np.abs(e).mean()) / tm if tm > 0 else None,
                "rel_bias": float(e.mean()) / tm if tm > 0 else None}

    rows = []
    err_default = hw_err_default = None
    for name, knobs in todo:
        if name == "default":
            b = default
        else:
            print(f"bake {name}", flush=True)
            try:
                b = bake_one(hairgi, stage, work / f"s{len(rows):02d}.usdc", _params(knobs, derived), args.threads, args.reuse)
            except Exception as exc:  # a setting the core rejects is reported, not fatal
                rows.append({"name": name, "knobs": knobs, "failed": str(exc)})
                continue
        pts = pts0 if name == "default" else read_points(hv, work / f"s{len(rows):02d}.usdc", frame)
        ours, exact, dist = lookup(pts, q)
        lk, _ = error_stats(ours, ref, halves, err_default)
        if name == "default":
            err_default = ours - ref
        own, own_halves, n_paired, own_at = own_points(pts)
        ie = indirect_error(own_at)
        st, e = error_stats(own, 0.5 * (own_halves[0] + own_halves[1]), own_halves)
        st["mae_se"] = float(np.abs(e).std(ddof=1) / math.sqrt(len(e)))
        st["n_same_as_default_queries"] = int(n_paired)
        kk, ecpu, ewall = embree_at(st["mae"])
        hw_ao, hw_halves, _ = hairwide(pts)
        hw_ref = 0.5 * (hw_halves[0] + hw_halves[1])
        hwst, _ = error_stats(hw_ao, hw_ref, hw_halves, hw_err_default)
        if name == "default":
            hw_err_default = hw_ao - hw_ref
        kk_hw = k_at_error(ks, [e["mae_hairwide"] for e in embree], hwst["mae"])
        hwst["embree_k_at_equal_error"] = kk_hw
        hwst["embree_cpu_seconds_at_equal_error"] = None if kk_hw is None else build_cpu + float(np.interp(
            math.log2(kk_hw), np.log2(ks), [e["trace_cpu_seconds_hairwide"] for e in embree])) * n_total / len(np.unique(hw_def_idx))
        row = {"name": name, "knobs": knobs, **b, "error": st, "hairwide_error": hwst, "lookup_error": lk,
               "indirect_error": ie, "exact_matches": int(exact.sum()),
               "mean_lookup_distance": float(dist[~exact].mean()) if (~exact).any() else 0.0,
               "embree_k_at_equal_error": kk, "embree_cpu_seconds_at_equal_error": ecpu,
               "embree_wall_seconds_at_equal_error": ewall}
        rows.append(row)
        print(f"  {name}: MAE {st['mae']:.4f} ± {st['mae_se']:.4f} (halves {st['mae_half_a']:.4f}/{st['mae_half_b']:.4f}, "
              f"{n_paired} paired), hair-wide MAE {hwst['mae']:.4f}, lookup MAE {lk['mae']:.4f}, "
              + ("" if not ie or ie["rel_mae"] is None else
                 f"indirect rel. MAE {100 * ie['rel_mae']:.1f} % bias {100 * ie['rel_bias']:+.1f} %, ") +
              f"{b['cpu_seconds']:.1f} CPU s, {b['wall_seconds']:.1f} wall s, {b['n_points']} points, "
              f"exact {int(exact.sum())}/{n_q}, Embree K={kk}", flush=True)
        del pts
    good = [r for r in rows if "failed" not in r]
    front = pareto(good)
    for i, r in enumerate(good):
        r["on_pareto_front"] = i in front
    res = {
        "scene": f"examples/make_groom.py --curves {args.curves} --frames 1", "frame": hv._time_value(frame),
        "n_hair_points_default": n_total, "query_points": n_q, "reference_rays": 2 * half, "seed": args.seed,
        "reference_noise_rms": ref_noise, "reference_mean": float(np.nanmean(ref)),
        "embree_build_cpu_seconds": build_cpu, "embree_build_wall_seconds": build_wall,
        "reference_cpu_seconds": ref_cpu, "embree": embree, "derived_defaults": derived,
        "warmup_bake": {k: warmup[k] for k in ("cpu_seconds", "wall_seconds")}, "threads": args.threads, "cpu_count": os.cpu_count(), "load_average_end": list(os.getloadavg()),
        "settings": rows, "pareto_front": [good[i]["name"] for i in front],
        "bench_wall_seconds": time.perf_counter() - t_start,
    }
    tmp = f"{args.json}.tmp-{os.getpid()}"
    Path(tmp).write_text(json.dumps(res, indent=1) + "\n")
    os.replace(tmp, args.json)
    write_svg(args.svg, good, front, embree,
              f"AO error vs time, example groom ({args.curves} curves, 1 frame), {n_q} points, "
              f"{2 * half}-ray reference")
    print(markdown_table(res))
    print(f"wrote {args.json}, {args.svg} ({res['bench_wall_seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
