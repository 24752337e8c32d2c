"""What the reader takes from a stage: every curve type/basis/wrap, and what a
renderer would leave out (invisible, guide, proxy, NurbsCurves, HermiteCurves)."""

from __future__ import annotations

import numpy as np
from pxr import Usd, UsdGeom

from conftest import bake_cli

COMBOS = [f"{b}_{w}" for b in ("Linear", "Bezier", "Bspline", "CatmullRom") for w in ("Nonperiodic", "Periodic", "Pinned")]


def test_every_combination_is_read_and_left_out_prims_are_listed(fixtures_dir, tmp_path):
    out, rep, _ = bake_cli(fixtures_dir / "all_bases.usda", tmp_path, "--no-filter")
    frame = rep["frame_reports"][0]
    read = {p["prim"]: p for p in frame["hair_prims"]}
    for combo in COMBOS:
        p = read[f"/World/Bases/{combo}"]
        assert p["valid_curves"] == p["curves"] > 0, p
    left_out = {p["prim"]: p["reason"] for p in rep["left_out"]}
    assert "NurbsCurves" in left_out["/World/Skipped/Nurbs"]
    assert "HermiteCurves" in left_out["/World/Skipped/Hermite"]
    assert "invisible" in left_out["/World/Invisible"]
    assert "guide" in left_out["/World/GuidePurpose"]
    assert "proxy" in left_out["/World/ProxyPurpose"]
    for path in left_out:
        assert not any(p.startswith(path) for p in read), path
    assert frame["warnings"] == [] and frame["skipped_prims"] == []


def test_baked_points_stay_in_their_curves_hull_in_world_space(fixtures_dir, tmp_path):
    """B-spline and Bézier points lie in the convex hull of their CVs (checked by
    the bounding box of the curve's world-space CVs), instance proxies included."""
    src = fixtures_dir / "all_bases.usda"
    out, rep, _ = bake_cli(src, tmp_path, "--no-filter", "--curve-fraction", "1", "--spacing", "0.05")
    stage = Usd.Stage.Open(str(out))
    scene = Usd.Stage.Open(str(src))
    checked = 0
    for hair_path in ["/World/Bases/Bezier_Nonperiodic", "/World/Bases/Bspline_Nonperiodic",
                      "/World/Bases/Bspline_Periodic", "/World/Instances/A/Curves", "/World/Instances/B/Curves"]:
        prim = scene.GetPrimAtPath(hair_path)
        curves = UsdGeom.BasisCurves(prim)
        world = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode.Default()))
        cvs = np.asarray(curves.GetPointsAttr().Get())
        cvs_world = cvs @ world[:3, :3] + world[3, :3]
        counts = np.asarray(curves.GetCurveVertexCountsAttr().Get())
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        pts_prim = stage.GetPrimAtPath("/HairGI" + hair_path)
        p = np.asarray(UsdGeom.Points(pts_prim).GetPointsAttr().Get())
        ci = np.asarray(UsdGeom.PrimvarsAPI(pts_prim).GetPrimvar("hairgi:curveIndex").Get())
        assert len(p) > 0
        for i in range(len(counts)):
            mine = p[ci == i]
            hull = cvs_world[starts[i]:starts[i] + counts[i]]
            assert len(mine) > 0, (hair_path, i)
            assert np.all(mine >= hull.min(axis=0) - 1e-4) and np.all(mine <= hull.max(axis=0) + 1e-4), (hair_path, i)
            checked += len(mine)
    # The two instances share a prototype but sit in different places.
    a = np.asarray(UsdGeom.Points(stage.GetPrimAtPath("/HairGI/World/Instances/A/Curves")).GetPointsAttr().Get())
    b = np.asarray(UsdGeom.Points(stage.GetPrimAtPath("/HairGI/World/Instances/B/Curves")).GetPointsAttr().Get())
    assert a.shape == b.shape and not np.allclose(a, b)
    assert checked > 50
