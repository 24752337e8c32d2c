"""Filter speed-ups against the exact field on a real scene (default: the example groom).

    .venv/bin/python benches/filter_sweep_scene.py [SCENE] [--frame F]

Bakes one frame with the filter only (no fade, no GI) at each setting of
eval_spacing × neighbour_fraction, and compares with the exact filter
(eval_spacing 0, neighbour_fraction 1), point by point through each point's
identity (curveIndex, u): mean and 95th-percentile angle between normals on the
points both keep, the fraction of points whose keep/drop decision changed, and
the filter stage's time, as a ratio to the exact run's in the same process.
Prints a markdown table.
"""

import argparse
import os
import subprocess
import sys
import tempfile

import numpy as np

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, os.path.join(ROOT, "usd_bridge", "python"))
import hairgi  # noqa: E402
from hairgi import usd_io  # noqa: E402


def run(stage, frame, filter_params):
    res = hairgi.bake(stage, frames=str(frame), params={"stages": {"fade": False, "gi": False}, "filter": filter_params})
    from pxr import UsdGeom  # the bench reads the in-memory layer back

    view = usd_io.Usd.Stage.Open(res.layer)
    points = {}
    for prim in view.Traverse():
        if prim.IsA(UsdGeom.Points) and str(prim.GetPath()).startswith("/HairGI"):
            api = UsdGeom.PrimvarsAPI(prim)
            c = np.asarray(api.GetPrimvar("hairgi:curveIndex").Get(frame))
            u = np.asarray(api.GetPrimvar("hairgi:u").Get(frame))
            n = np.asarray(UsdGeom.Points(prim).GetNormalsAttr().Get(frame))
            for i in range(len(c)):
                points[(str(prim.GetPath()), int(c[i]), float(u[i]))] = n[i]
    rep = res.report["frame_reports"][0]
    stage_rep = next(s for s in rep["stages"] if s["stage"] == "filter")
    return points, stage_rep["seconds"], stage_rep["n_in"]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("scene", nargs="?")
    ap.add_argument("--frame", type=float, default=1.0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        scene = args.scene
        if scene is None:
            scene = os.path.join(tmp, "groom.usdc")
            subprocess.run([sys.executable, os.path.join(ROOT, "examples", "make_groom.py"), scene], check=True, capture_output=True)
        stage = usd_io.open_stage(scene)
        # Thinning off, so that a point's survival is the interior decision alone.
        base = {"thin_spacing": 0.0}
        exact, t_exact, n_in = run(stage, args.frame, {**base, "eval_spacing": 0.0, "neighbour_fraction": 1.0})
        print(f"scene {os.path.basename(scene)}, frame {args.frame:g}: {n_in} points in, exact filter "
              f"{t_exact:.2f} s ({n_in / t_exact:,.0f} points/s), {len(exact)} kept\n")
        print("| eval_spacing | neighbour_fraction | time / exact | mean angle (°) | p95 angle (°) | decisions changed |")
        print("|---:|---:|---:|---:|---:|---:|")
        for es in (0.125, 0.25, 0.5):
            for nf in (1.0, 0.5, 0.25):
                got, t, _ = run(stage, args.frame, {**base, "eval_spacing": es, "neighbour_fraction": nf})
                common = exact.keys() & got.keys()
                a = np.array([exact[k] for k in common])
                b = np.array([got[k] for k in common])
                ang = np.degrees(np.arccos(np.clip((a * b).sum(axis=1), -1, 1)))
                changed = len(exact.keys() ^ got.keys()) / n_in
                print(f"| {es} | {nf} | {t / t_exact:.3f} | {ang.mean():.2f} | {np.percentile(ang, 95):.2f} | {100 * changed:.2f}% |")


if __name__ == "__main__":
    main()
