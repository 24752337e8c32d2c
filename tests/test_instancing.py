"""Instanced input: meshes and hair inside an instance are read, occlude and
receive, but an ``over`` cannot reach them; the run says so instead of writing
opinions USD would ignore."""

from __future__ import annotations

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, Vt

from conftest import bake_cli


def _scene(path):
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    # The prototype: a ground plane, referenced by an instanceable prim.
    stage.CreateClassPrim("/Proto")  # abstract: only its instances are in the scene
    n = 6
    xs = np.linspace(-3, 3, n)
    pts = [Gf.Vec3f(float(x), 0.0, float(z)) for z in xs for x in xs]
    counts, idx = [], []
    for j in range(n - 1):
        for i in range(n - 1):
            a = j * n + i
            counts.append(4)
            idx += [a, a + n, a + n + 1, a + 1]
    ground = UsdGeom.Mesh.Define(stage, "/Proto/Ground")
    ground.CreatePointsAttr(Vt.Vec3fArray(pts))
    ground.CreateFaceVertexCountsAttr(counts)
    ground.CreateFaceVertexIndicesAttr(idx)
    inst = UsdGeom.Xform.Define(stage, "/World/Set")
    inst.GetPrim().GetReferences().AddInternalReference("/Proto")
    inst.GetPrim().SetInstanceable(True)
    # Hair standing on the instanced ground (not instanced itself).
    rng = np.random.default_rng(3)
    roots = rng.uniform(-1, 1, size=(200, 2))
    cvs = []
    for x, z in roots:
        cvs += [Gf.Vec3f(float(x), 0.02 + 0.5 * k, float(z)) for k in range(4)]
    hair = UsdGeom.BasisCurves.Define(stage, "/World/Hair")
    hair.CreateTypeAttr(UsdGeom.Tokens.linear)
    hair.CreateCurveVertexCountsAttr([4] * len(roots))
    hair.CreatePointsAttr(Vt.Vec3fArray(cvs))
    hair.CreateWidthsAttr(Vt.FloatArray([0.02]))
    hair.SetWidthsInterpolation(UsdGeom.Tokens.constant)
    stage.GetRootLayer().Save()
    return path


def test_instanced_mesh_occludes_but_gets_no_over(tmp_path):
    src = _scene(tmp_path / "instanced.usda")
    args = ("--curve-fraction", "1", "--spacing", "0.1", "--radius", "0.5", "--microbuffer", "8", "--threads", "2",
            "--fade-distance", "0.05")
    out, rep, _ = bake_cli(src, tmp_path, *args)
    skipped = [s for f in rep["frame_reports"] for s in f["skipped_stages"] if s["stage"] == "mesh results"]
    assert len(skipped) == 1 and "/World/Set/Ground" in skipped[0]["reason"], skipped
    layer = Sdf.Layer.FindOrOpen(str(out))
    assert layer.GetPrimAtPath("/World/Set/Ground") is None  # no over USD would ignore
    # The instanced ground still occludes: the hair near it is darker than at its tips.
    stage = Usd.Stage.Open(str(out))
    pts = UsdGeom.Points(stage.GetPrimAtPath("/HairGI/World/Hair"))
    p = np.asarray(pts.GetPointsAttr().Get())
    ao = np.asarray(UsdGeom.PrimvarsAPI(pts).GetPrimvar("ao").Get())
    assert len(p) > 20
    low, high = ao[p[:, 1] < 0.4], ao[p[:, 1] > 1.2]
    assert len(low) and len(high) and low.mean() > high.mean() + 0.05, (low.mean(), high.mean())
    # Without instancing the same mesh gets its over and the same hair AO.
    flat = Usd.Stage.Open(str(src))
    flat.GetPrimAtPath("/World/Set").SetInstanceable(False)
    flat.GetRootLayer().Export(str(tmp_path / "flat.usda"))
    out2, rep2, _ = bake_cli(tmp_path / "flat.usda", tmp_path, *args, name="flat_out.usda")
    assert not [s for f in rep2["frame_reports"] for s in f["skipped_stages"] if s["stage"] == "mesh results"]
    stage2 = Usd.Stage.Open(str(out2))
    ground = stage2.GetPrimAtPath("/World/Set/Ground")
    assert len(UsdGeom.PrimvarsAPI(ground).GetPrimvar("ao").Get()) == 36
    ao2 = np.asarray(UsdGeom.PrimvarsAPI(stage2.GetPrimAtPath("/HairGI/World/Hair")).GetPrimvar("ao").Get())
    np.testing.assert_allclose(ao, ao2, atol=1e-6)
