"""The animated example groom: identity of points across frames, determinism
across thread counts, and the output contract (paths, primvars, metadata)."""

from __future__ import annotations

import os

import numpy as np
from pxr import Sdf, Usd, UsdGeom

from conftest import bake_cli

HAIR = "/HairGI/World/Character/Hair"


def _samples(prim, name):
    attr = prim.GetAttribute(name)
    return {t: np.asarray(attr.Get(t)) for t in attr.GetTimeSamples()}


def test_points_keep_their_identity_on_every_frame(groom, tmp_path):
    out, rep, _ = bake_cli(groom, tmp_path, "--no-filter", "--no-fade", "--no-gi")
    stage = Usd.Stage.Open(str(out))
    prim = stage.GetPrimAtPath(HAIR)
    assert prim and prim.IsA(UsdGeom.Points)
    curves = _samples(prim, "primvars:hairgi:curveIndex")
    us = _samples(prim, "primvars:hairgi:u")
    assert sorted(curves) == [1.0, 2.0, 3.0]
    ids = {t: sorted(zip(curves[t].tolist(), us[t].tolist())) for t in curves}
    first = ids[1.0]
    assert len(first) > 100
    assert all(v == first for v in ids.values())
    # The points move with the hair, so the positions differ between frames.
    pts = _samples(prim, "points")
    assert not np.allclose(pts[1.0], pts[3.0])
    # About 15% of the curves are chosen.
    n_chosen = len({c for c, _ in first})
    assert 0.11 * 600 <= n_chosen <= 0.19 * 600, n_chosen


def test_output_is_byte_identical_for_one_and_two_threads(groom, tmp_path):
    a, _, _ = bake_cli(groom, tmp_path, "--threads", "1", name="t1.usda")
    b, _, _ = bake_cli(groom, tmp_path, "--threads", "2", name="t2.usda")
    assert a.read_bytes() == b.read_bytes()


def test_output_contract(groom, tmp_path):
    out, rep, _ = bake_cli(groom, tmp_path, name="contract.usdc")
    layer = Sdf.Layer.FindOrOpen(str(out))
    assert layer.subLayerPaths[0] == os.path.relpath(groom, tmp_path)
    stage = Usd.Stage.Open(str(out))
    src = Usd.Stage.Open(str(groom))
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.GetStageUpAxis(src)
    assert UsdGeom.GetStageMetersPerUnit(stage) == UsdGeom.GetStageMetersPerUnit(src)
    assert stage.GetDefaultPrim().GetPath() == src.GetDefaultPrim().GetPath()
    prim = stage.GetPrimAtPath(HAIR)
    pts = UsdGeom.Points(prim)
    for t in (1.0, 2.0, 3.0):
        p = np.asarray(pts.GetPointsAttr().Get(t))
        w = np.asarray(pts.GetWidthsAttr().Get(t))
        n = np.asarray(pts.GetNormalsAttr().Get(t))
        ao = np.asarray(UsdGeom.PrimvarsAPI(prim).GetPrimvar("ao").Get(t))
        ext = np.asarray(pts.GetExtentAttr().Get(t))
        assert len(p) == len(w) == len(n) == len(ao) > 0
        assert np.all((ao >= 0) & (ao <= 1))
        assert np.allclose(np.linalg.norm(n, axis=1), 1, atol=1e-4)
        half = w.max() / 2
        assert np.allclose(ext[0], p.min(axis=0) - half) and np.allclose(ext[1], p.max(axis=0) + half)
    # Points are in world space: inside the world bound of the input hair.
    hair = UsdGeom.BasisCurves(src.GetPrimAtPath("/World/Character/Hair"))
    cache = UsdGeom.BBoxCache(1.0, [UsdGeom.Tokens.default_, UsdGeom.Tokens.render])
    box = cache.ComputeWorldBound(hair.GetPrim()).ComputeAlignedRange()
    p = np.asarray(pts.GetPointsAttr().Get(1.0))
    lo, hi = np.array(box.GetMin()), np.array(box.GetMax())
    assert np.all(p >= lo - 1e-3) and np.all(p <= hi + 1e-3)
    # Every stage reports its time and counts.
    for frame in rep["frame_reports"]:
        names = [s["stage"] for s in frame["stages"]]
        for stage_name in ("read", "bake", "filter", "normals", "gi", "write"):
            assert stage_name in names, names
        for s in frame["stages"]:
            assert s["seconds"] >= 0 and s["n_in"] >= 0 and s["n_out"] >= 0


def test_live_stage_api_leaves_the_stage_alone(groom, tmp_path):
    import hairgi

    stage = Usd.Stage.Open(str(groom))
    before = stage.GetRootLayer().ExportToString()
    result = hairgi.bake(stage, frames="1", params={"stages": {"gi": False}})
    assert result.out_path is None
    assert stage.GetRootLayer().ExportToString() == before
    assert not stage.GetRootLayer().dirty
    # The in-memory layer can be composed over the live stage.
    view = Usd.Stage.Open(result.layer)
    assert view.GetPrimAtPath(HAIR).IsA(UsdGeom.Points)
    assert result.report["frames"] == [1.0]
