#!/usr/bin/env python
"""hairgi's hair AO against Embree's native round curves: the ray tracer a
renderer would use, at equal error.

    .venv/bin/python benches/native_curves.py SCENE.usd BAKED.usdc [--report BAKED.report.json]
        [--frame F] [--points 300] [--truth-rays 1024] [--rays 4,8,16,...] [--json OUT.json]

Needs Debian's libembree-dev (Embree 3.13) and a C compiler: the tracer,
``benches/native_curves/hg_embree.c``, is compiled on first use into
``build/native_curves/``. It builds one scene per frame: every visible
BasisCurves prim as Embree round curves of its own basis (bspline, Catmull-Rom,
Bézier or linear; pinned ends with their phantom points, periodic curves
wrapped; radius per CV from the widths, the same world scale as hairgi) and
every visible Mesh as triangles, then traces occlusion rays.

The rays are ``hairgi.groundtruth``'s: the same cosine directions per
(prim, curve, u) stream and the same origin bias; a receiver's own strand is
passed through nearer than ``OWN_STRAND_WINDOW_WIDTHS`` local widths (plus
one), as the ground truth passes it through within that arc window.

Measured, at ``--points`` random hair points per prim of the baked frame:
the truth (``hairgi.groundtruth``, tubes, ``--truth-rays``), hairgi's error
there, and for each K of ``--rays`` the native tracer's error and its time
for the whole frame: its scene build plus its trace time scaled to every hair
point of the frame (tracing is linear in rays). Prints a table and writes
JSON.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from pxr import Usd

from hairgi import groundtruth as gt
from hairgi import verify as hv

HERE = Path(__file__).resolve().parent
SOURCE = HERE / "native_curves" / "hg_embree.c"
BUILD = HERE.parent / "build" / "native_curves"
KINDS = {"linear": 0, "bezier": 1, "bspline": 2, "catmullRom": 3}


def library() -> ctypes.CDLL:
    """The compiled tracer (compiled here when missing or older than its source)."""
    lib = BUILD / "libhg_embree.so"
    if not lib.exists() or lib.stat().st_mtime < SOURCE.stat().st_mtime:
        BUILD.mkdir(parents=True, exist_ok=True)
        tmp = lib.with_suffix(f".{os.getpid()}.tmp")
        cmd = ["cc", "-O2", "-fPIC", "-shared", "-fopenmp", str(SOURCE), "-lembree3", "-o", str(tmp)]
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode != 0:
            raise SystemExit(f"native_curves: could not build the tracer ({' '.join(cmd)}):\n{r.stderr}\n"
                             "It needs Debian's libembree-dev (apt-get install libembree-dev) and a C compiler.")
        os.replace(tmp, lib)
    so = ctypes.CDLL(str(lib))
    p, i, f, d = ctypes.c_void_p, ctypes.c_int, ctypes.c_float, ctypes.c_double
    so.hg_scene_new.restype = p
    so.hg_add_curves.argtypes = [p, i, p, i, p, i, p]
    so.hg_add_mesh.argtypes = [p, p, i, p, i]
    so.hg_commit.argtypes = [p]
    so.hg_commit.restype = d
    so.hg_occluded.argtypes = [p, ctypes.c_long, p, p, p, p, p, p, p, i]
    so.hg_occluded.restype = d
    so.hg_scene_free.argtypes = [p]
    del f
    return so


def _ptr(a: np.ndarray):
    return a.ctypes.data_as(ctypes.c_void_p)


class NativeCurvesScene:
    """Every visible hair curve (round curves) and mesh of a stage at one time."""

    def __init__(self, stage, time_code, lib=None):
        self.lib = lib or library()
        tc = time_code if isinstance(time_code, Usd.TimeCode) else Usd.TimeCode(float(time_code))
        curve_prims, mesh_prims = gt.visible_prims(stage, tc)
        hairs = [h for h in (gt.read_hair(p, tc) for p in curve_prims) if h is not None]
        meshes = [(str(p.GetPath()),) + tuple(gt.read_mesh_world(p, tc)) for p in mesh_prims]
        pts = [cv for h in hairs for cv in h.cvs_world if cv is not None] + [m[1] for m in meshes if len(m[1])]
        stacked = np.concatenate(pts) if pts else np.zeros((1, 3))
        lo, hi = stacked.min(axis=0), stacked.max(axis=0)
        self.origin = 0.5 * (lo + hi)
        self.diagonal = float(np.linalg.norm(hi - lo)) or 1.0
        self.scene = self.lib.hg_scene_new()
        if not self.scene:
            raise SystemExit("native_curves: rtcNewDevice failed")
        self._keep = []
        self.hair = {}  # path -> (HairCurvesWorld, geom id)
        self.n_segments = 0
        for h in hairs:
            v, first, curve = self._segments(h)
            if len(first) == 0:
                continue
            kind = KINDS["linear" if h.ctype == "linear" else h.basis]
            self._keep += [v, first, curve]
            gid = self.lib.hg_add_curves(self.scene, kind, _ptr(v), len(v), _ptr(first), len(first), _ptr(curve))
            self.hair[h.path] = (h, gid)
            self.n_segments += len(first)
        self.n_triangles = 0
        for _, pw, tris, _nrm in meshes:
            if len(tris) == 0:
                continue
            v = np.ascontiguousarray(pw - self.origin, dtype=np.float32)
            t = np.ascontiguousarray(tris, dtype=np.uint32)
            self._keep += [v, t]
            self.lib.hg_add_mesh(self.scene, _ptr(v), len(v), _ptr(t), len(t))
            self.n_triangles += len(t)
        self.build_seconds = float(self.lib.hg_commit(self.scene))
        self.trace_seconds = 0.0
        self.n_rays = 0

    def _segments(self, h):
        """Per segment its 2 or 4 vertices (x, y, z, radius) in a row, the
        index of its first vertex, and its curve."""
        per = 2 if h.ctype == "linear" else 4
        verts, curves = [], []
        for c, cv in enumerate(h.cvs_world):
            if cv is None:
                continue
            n = len(cv)
            idx = gt.segment_cv_indices(h.ctype, h.basis, h.wrap, n)
            phantom = gt.has_phantoms(h.ctype, h.basis, h.wrap)
            ext = gt._with_phantoms(cv) if phantom else cv
            off = 1 if phantom else 0
            kind, wv = h.widths[c]
            if kind == "vertex" and len(wv) == n:
                wext = gt._with_phantoms(wv) if phantom else wv
                radius = 0.5 * np.maximum(wext[idx + off], 0.0)
            else:
                # Constant or varying widths: each segment at its middle's width.
                segs = len(idx)
                um = (np.arange(segs) + 0.5) / segs
                radius = np.repeat(0.5 * gt.eval_width(h.ctype, h.basis, h.wrap, h.widths[c], um)[:, None], per, axis=1)
            xyz = ext[idx + off] - self.origin  # (segs, per, 3)
            verts.append(np.concatenate([xyz, radius[..., None]], axis=2).reshape(-1, 4))
            curves.append(np.full(len(idx), c, dtype=np.int32))
        if not verts:
            return np.zeros((0, 4), np.float32), np.zeros(0, np.uint32), np.zeros(0, np.int32)
        v = np.ascontiguousarray(np.concatenate(verts), dtype=np.float32)
        first = np.arange(0, len(v), per, dtype=np.uint32)
        return v, first, np.ascontiguousarray(np.concatenate(curves))

    @property
    def default_bias(self):
        return gt.DEFAULT_BIAS_FRACTION * self.diagonal

    def own_strand(self, hair_path, curve_index, u):
        """Per receiver (geom, curve, distance) for :meth:`ambient_occlusion`."""
        h, gid = self.hair[hair_path]
        ci = np.asarray(curve_index, dtype=np.int64)
        u = np.asarray(u, dtype=np.float64)
        dist = np.zeros(len(u))
        for c in np.unique(ci):
            sel = ci == c
            if 0 <= c < len(h.cvs_world) and h.cvs_world[c] is not None:
                w = gt.eval_width(h.ctype, h.basis, h.wrap, h.widths[c], u[sel])
                dist[sel] = (gt.OWN_STRAND_WINDOW_WIDTHS + 1.0) * w
        return np.full(len(u), gid, dtype=np.int32), ci.astype(np.int32), dist.astype(np.float32)

    def ambient_occlusion(self, points, normals, n_rays, seed=0, bias=None, stream_ids=None, own=None, reference=None,
                          threads=0):
        """As ``GroundTruthScene.ambient_occlusion`` (same rays), with ``own``
        from :meth:`own_strand`."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        nrm = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
        nrm = nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-30)
        k = int(n_rays)
        bias = self.default_bias if bias is None else bias
        sid = np.arange(len(p), dtype=np.uint64) if stream_ids is None else np.asarray(stream_ids, dtype=np.uint64)
        u1, u2 = gt.uniform_pairs(sid, k, seed)
        d = np.ascontiguousarray(gt.cosine_directions(nrm, u1, u2, reference).reshape(-1, 3), dtype=np.float32)
        o = np.ascontiguousarray(np.repeat(p - self.origin + bias * nrm, k, axis=0), dtype=np.float32)
        tfar = np.full(len(o), 3.0e37, dtype=np.float32)
        out = np.zeros(len(o), dtype=np.uint8)
        args = [None, None, None]
        if own is not None:
            args = [np.ascontiguousarray(np.repeat(np.asarray(x), k)) for x in own]
        secs = self.lib.hg_occluded(self.scene, len(o), _ptr(o), _ptr(d), _ptr(tfar),
                                    *(None if a is None else _ptr(a) for a in args), _ptr(out), int(threads))
        self.trace_seconds += secs
        self.n_rays += len(o)
        ao = out.reshape(len(p), k).mean(axis=1)
        return ao, np.sqrt(ao * (1 - ao) / k), secs

    def close(self):
        if self.scene:
            self.lib.hg_scene_free(self.scene)
            self.scene = None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scene")
    ap.add_argument("baked")
    ap.add_argument("--report", help="the bake's JSON report: its GI and whole-frame seconds go beside the tracer's")
    ap.add_argument("--frame", type=float, default=None, help="frame (default: the first of the bake)")
    ap.add_argument("--points", type=int, default=300)
    ap.add_argument("--truth-rays", type=int, default=1024)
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
    truth_scene = gt.GroundTruthScene(stage, tc)
    tube_build = time.perf_counter() - t0
    native = NativeCurvesScene(stage, tc)
    rows = {"ours": [], "truth": [], "native": {int(k): [] for k in a.rays.split(",")}}
    n_points_frame = 0
    native_trace = {int(k): 0.0 for k in a.rays.split(",")}
    queried = 0
    for prim, src in targets:
        if src not in truth_scene.hair or src not in native.hair:
            continue
        p, n, ao, ci, u = hv._read_hair_frame(prim, tc)
        n_points_frame += len(p)
        idx = np.sort(rng.permutation(len(p))[: a.points])
        ph = hv._hash_text(src)
        sid = np.array([int(gt.stream_id(ph, int(c), int(uu))) for c, uu in zip(ci[idx], u[idx].view(np.uint32))],
                       dtype=np.uint64)
        uu = u[idx].astype(np.float64)
        tan = truth_scene.strand_tangent(src, ci[idx], uu)
        truth, _ = truth_scene.ambient_occlusion(p[idx], n[idx], a.truth_rays, seed=a.seed, stream_ids=sid,
                                                 exclude=truth_scene.own_strand(src, ci[idx], uu), reference=tan)
        own = native.own_strand(src, ci[idx], uu)
        for k in rows["native"]:
            # An independent seed: the native estimate's noise is its own.
            est, _, secs = native.ambient_occlusion(p[idx], n[idx], k, seed=a.seed + 1, stream_ids=sid, own=own,
                                                    reference=tan)
            rows["native"][k].append(est)
            native_trace[k] += secs
        rows["ours"].append(ao[idx])
        rows["truth"].append(truth)
        queried += len(idx)
    native.close()
    ours = np.concatenate(rows["ours"])
    truth = np.concatenate(rows["truth"])
    ok = np.isfinite(ours) & np.isfinite(truth)
    result = {
        "scene": a.scene, "baked": a.baked, "time": None if tc.IsDefault() else tc.GetValue(),
        "points": int(ok.sum()), "points_in_frame": int(n_points_frame), "truth_rays": a.truth_rays,
        "native": {"segments": native.n_segments, "triangles": native.n_triangles,
                   "build_seconds": native.build_seconds, "threads": os.cpu_count()},
        "tubes_build_seconds": tube_build,
        "hairgi": {"mae": float(np.abs(ours - truth)[ok].mean()), "bias": float((ours - truth)[ok].mean())},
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
        result["rays"].append({"k": k, "mae": float(np.abs(est - truth)[ok].mean()),
                               "bias": float((est - truth)[ok].mean()), "trace_rays_per_second": 1.0 / per_ray if per_ray else None,
                               "frame_seconds": frame})
    print(f"{a.scene} t={result['time']}: {result['points']} points, truth {a.truth_rays} rays (tubes); "
          f"native curves {native.n_segments} segments + {native.n_triangles} triangles, BVH {native.build_seconds:.3f} s")
    h = result["hairgi"]
    print(f"hairgi: MAE {h['mae']:.4f} bias {h['bias']:+.4f}" + (f", GI {h['gi_seconds']:.2f} s, frame {h['frame_seconds']:.2f} s" if "gi_seconds" in h else ""))
    print(f"{'rays':>5} {'MAE':>7} {'bias':>8} {'Mrays/s':>8} {'frame s':>8}")
    for r in result["rays"]:
        print(f"{r['k']:>5} {r['mae']:7.4f} {r['bias']:+8.4f} {r['trace_rays_per_second'] / 1e6:8.2f} {r['frame_seconds']:8.3f}")
    if a.json:
        Path(a.json).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
