#!/usr/bin/env python
"""Dump what the transfer stage sees on one frame of a baked layer, for
`examples/transfer_bench.rs --load DIR`.

    python benches/transfer_dump.py BAKED.usdc OUT_DIR [--time T]

BAKED is a layer `hairgi bake` wrote (it sublayers its input, so it holds both
the hair BasisCurves and the /HairGI points). Every hair prim with /HairGI
points becomes one prim of the dump, numbered in traversal order. Positions go
to world space at time T (default 1), minus the centre of the CVs' bounding box,
in float32. Files in OUT_DIR, little-endian, no header:

    cloud_p.f32    cloud points, x y z
    cloud_ao.f32   their primvars:ao (a constant 0.5 when absent: a bake without GI)
    cloud_ind.f32  their primvars:indirect, r g b (absent when not authored)
    cloud_prim.u32 prim number per cloud point
    cvs_p.f32      every CV of every prim, x y z
    cvs_counts.i32 curveVertexCounts, prim after prim
    cvs_prims.u32  per prim: its number, curve count
"""

import argparse
import os

import numpy as np
from pxr import Usd, UsdGeom


def world(prim, pts, time):
    m = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(time), dtype=np.float64)
    return pts.astype(np.float64) @ m[:3, :3] + m[3, :3]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("baked")
    ap.add_argument("out")
    ap.add_argument("--time", type=float, default=1.0)
    a = ap.parse_args()
    stage = Usd.Stage.Open(a.baked)
    t = Usd.TimeCode(a.time)
    cloud_p, cloud_ao, cloud_ind, cloud_prim, cvs_p, counts, prims = [], [], [], [], [], [], []
    for prim in stage.Traverse():
        if not prim.IsA(UsdGeom.BasisCurves) or str(prim.GetPath()).startswith("/HairGI"):
            continue
        gi = stage.GetPrimAtPath("/HairGI" + str(prim.GetPath()))
        if not gi:
            continue
        n = len(prims)
        pts = np.array(gi.GetAttribute("points").Get(t), dtype=np.float32)
        pv = UsdGeom.PrimvarsAPI(gi)
        ao = pv.GetPrimvar("ao").Get(t) if pv.HasPrimvar("ao") else None
        ind = pv.GetPrimvar("indirect").Get(t) if pv.HasPrimvar("indirect") else None
        cloud_p.append(world(gi, pts, t))
        cloud_ao.append(np.full(len(pts), 0.5, np.float32) if ao is None else np.array(ao, np.float32))
        if ind is not None:
            cloud_ind.append(np.array(ind, np.float32))
        cloud_prim.append(np.full(len(pts), n, np.uint32))
        c = UsdGeom.BasisCurves(prim)
        cvs_p.append(world(prim, np.array(c.GetPointsAttr().Get(t), np.float32), t))
        cnt = np.array(c.GetCurveVertexCountsAttr().Get(t), np.int32)
        counts.append(cnt)
        prims.append((n, len(cnt)))
        print(f"{prim.GetPath()}: {len(pts)} cloud points, {len(cnt)} curves, {len(cvs_p[-1])} CVs, "
              f"ao {'yes' if ao is not None else 'no (0.5)'}, indirect {'yes' if ind is not None else 'no'}")
    if not prims:
        raise SystemExit(f"{a.baked}: no hair prim with /HairGI points")
    cv = np.concatenate(cvs_p)
    centre = 0.5 * (cv.min(axis=0) + cv.max(axis=0))
    os.makedirs(a.out, exist_ok=True)
    w = lambda name, arr: np.ascontiguousarray(arr).tofile(os.path.join(a.out, name))
    w("cloud_p.f32", (np.concatenate(cloud_p) - centre).astype("<f4"))
    w("cloud_ao.f32", np.concatenate(cloud_ao).astype("<f4"))
    if len(cloud_ind) == len(prims):
        w("cloud_ind.f32", np.concatenate(cloud_ind).astype("<f4"))
    elif os.path.exists(os.path.join(a.out, "cloud_ind.f32")):
        os.remove(os.path.join(a.out, "cloud_ind.f32"))
    w("cloud_prim.u32", np.concatenate(cloud_prim).astype("<u4"))
    w("cvs_p.f32", (cv - centre).astype("<f4"))
    w("cvs_counts.i32", np.concatenate(counts).astype("<i4"))
    w("cvs_prims.u32", np.array(prims, "<u4"))


if __name__ == "__main__":
    main()
