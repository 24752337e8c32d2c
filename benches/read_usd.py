"""Benchmark: reading curve CVs from USD into the core.

    .venv/bin/python benches/read_usd.py [--cvs 10000000] [--cvs-per-curve 100]

Writes a usdc stage with one BasisCurves prim of N CVs (bspline, vertex widths),
then times, in one run: opening the stage, `usd_io.read_frame` (USD → numpy, no
per-element Python), and the hand-over to Rust (`Session.plan`, which converts
the arrays into the core's types, moves them to local space in f64 and
validates every curve; then again with the default plan of 15% of the curves at
a 0.05 spacing). Prints one JSON line.
"""

import argparse
import json
import os
import sys
import tempfile
import time

import numpy as np
from pxr import Usd, UsdGeom, Vt

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "usd_bridge", "python"))
import hairgi  # noqa: E402
from hairgi import _core, usd_io  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--cvs", type=int, default=10_000_000)
    ap.add_argument("--cvs-per-curve", type=int, default=100)
    args = ap.parse_args()
    n_curves = args.cvs // args.cvs_per_curve
    n_cvs = n_curves * args.cvs_per_curve
    rng = np.random.default_rng(1)
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "curves.usdc")
        stage = Usd.Stage.CreateNew(path)
        curves = UsdGeom.BasisCurves.Define(stage, "/Hair")
        curves.CreateTypeAttr("cubic")
        curves.CreateBasisAttr("bspline")
        roots = rng.normal(size=(n_curves, 1, 3)).astype(np.float32)
        t = np.linspace(0, 1, args.cvs_per_curve, dtype=np.float32).reshape(1, -1, 1)
        pts = (roots + t * np.array([0, -1, 0], np.float32)).reshape(-1, 3)
        curves.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(pts)))
        curves.CreateCurveVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(n_curves, args.cvs_per_curve, np.int32)))
        curves.CreateWidthsAttr(Vt.FloatArray.FromNumpy(np.full(n_cvs, 0.01, np.float32)))
        curves.SetWidthsInterpolation("vertex")
        stage.Save()
        del stage, curves, pts

        t0 = time.perf_counter()
        stage = usd_io.open_stage(path)
        t_open = time.perf_counter() - t0
        index = usd_io.index_stage(stage, usd_io.Selection(), Usd.TimeCode.Default())
        t0 = time.perf_counter()
        frame = usd_io.read_frame(stage, index, Usd.TimeCode.Default(), (1920, 1080), [])
        t_read = time.perf_counter() - t0
        # Hand-over alone: a plan that chooses almost nothing costs only the
        # conversion to local space and the validation of every curve.
        session = _core.Session(json.dumps({"bake": {"spacing": 0.05, "curve_fraction": 1e-4}}), 0, False)
        t0 = time.perf_counter()
        session.plan(frame)
        t_to_core = time.perf_counter() - t0
        session = _core.Session(json.dumps({"bake": {"spacing": 0.05}}), 0, False)
        t0 = time.perf_counter()
        session.plan(frame)
        t_plan = time.perf_counter() - t0
    print(json.dumps({
        "cvs": n_cvs, "curves": n_curves, "open_s": round(t_open, 3), "read_s": round(t_read, 3),
        "read_cvs_per_s": round(n_cvs / t_read), "to_core_s": round(t_to_core, 3), "to_core_and_plan_s": round(t_plan, 3), "version": hairgi.__version__,
    }))


if __name__ == "__main__":
    main()
