"""The transfer stage: ao / indirect on every CV of every hair curve, as
primvars of an over of the hair BasisCurves prim (schemas/README.md), and its
error against Embree ground truth on the example groom (docs/transfer.md)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from pxr import Sdf, Usd, UsdGeom

from conftest import bake_cli

HAIR = "/World/Character/Hair"


def _cv_primvar(stage, name, t):
    pv = UsdGeom.PrimvarsAPI(stage.GetPrimAtPath(HAIR)).GetPrimvar(name)
    return None if not pv or not pv.HasAuthoredValue() else np.asarray(pv.Get(t))


@pytest.fixture(scope="module")
def baked(groom, tmp_path_factory):
    out_dir = tmp_path_factory.mktemp("transfer")
    out, rep, _ = bake_cli(groom, out_dir, name="groom_gi.usda")
    return out, rep


def test_every_cv_of_every_curve_gets_ao_and_indirect(groom, baked):
    out, rep = baked
    layer = Sdf.Layer.FindOrOpen(str(out))
    spec = layer.GetPrimAtPath(HAIR)
    assert spec is not None and spec.specifier == Sdf.SpecifierOver
    assert spec.properties["primvars:ao"].GetInfo("interpolation") == "vertex"
    assert spec.properties["primvars:indirect"].GetInfo("interpolation") == "vertex"
    assert str(spec.properties["primvars:ao"].typeName) == "float[]"
    assert str(spec.properties["primvars:indirect"].typeName) == "color3f[]"
    stage = Usd.Stage.Open(str(out))
    src = Usd.Stage.Open(str(groom))
    curves = UsdGeom.BasisCurves(src.GetPrimAtPath(HAIR))
    assert stage.GetPrimAtPath(HAIR).IsA(UsdGeom.BasisCurves)  # the over composes onto the input's prim
    for t in (1.0, 2.0, 3.0):
        n_cvs = len(curves.GetPointsAttr().Get(t))
        ao = _cv_primvar(stage, "ao", t)
        ind = _cv_primvar(stage, "indirect", t)
        assert len(ao) == n_cvs and ind.shape == (n_cvs, 3)
        assert np.all(np.isfinite(ao)) and np.all((ao >= 0) & (ao <= 1))
        assert np.all(np.isfinite(ind)) and np.all(ind >= 0)
        # Not a constant: the CVs see the spread of the cloud's values.
        assert ao.std() > 0.02
    assert sorted(layer.GetPropertyAtPath(HAIR + ".primvars:ao").GetInfo("timeSamples").keys()) == [1.0, 2.0, 3.0]
    for frame in rep["frame_reports"]:
        st = {s["stage"]: s for s in frame["stages"]}["transfer"]
        n_cvs = sum(h["cvs"] for h in frame["hair_prims"])
        assert st["n_in"] == st["n_out"] == n_cvs
        assert st["seconds"] >= 0
        # The cloud is the hair points written to /HairGI.
        assert st["stats"]["cloud_points"] == {s["stage"]: s for s in frame["stages"]}["write"]["n_out"] > 0
        assert st["stats"]["k"] == 8 and st["stats"]["kernel"] == "shepard"
        assert 0 < st["stats"]["nearest_distance_median"] <= st["stats"]["nearest_distance_max"]


def test_cv_values_match_the_cloud_where_the_cloud_is(baked):
    """A CV of a baked curve lies among its curve's points: its transferred ao is
    close to theirs (the baked points' own values, not some other field)."""
    out, _ = baked
    stage = Usd.Stage.Open(str(out))
    pts = UsdGeom.Points(stage.GetPrimAtPath("/HairGI" + HAIR))
    p = np.asarray(pts.GetPointsAttr().Get(1.0), dtype=np.float64)
    ao_pts = np.asarray(UsdGeom.PrimvarsAPI(pts).GetPrimvar("ao").Get(1.0))
    cvs = np.asarray(UsdGeom.BasisCurves(stage.GetPrimAtPath(HAIR)).GetPointsAttr().Get(1.0), dtype=np.float64)
    ao_cv = _cv_primvar(stage, "ao", 1.0)
    d2 = ((cvs[:, None, :] - p[None, :, :]) ** 2).sum(-1)
    nearest = d2.argmin(axis=1)
    dist = np.sqrt(d2[np.arange(len(cvs)), nearest])
    close = dist < np.quantile(dist, 0.05)
    assert close.sum() > 50
    assert np.abs(ao_cv[close] - ao_pts[nearest[close]]).mean() < 0.05
    # Far from the cloud, the nearest point's value is no longer reproduced exactly.
    assert np.abs(ao_cv - ao_pts[nearest]).max() > 0.0


def test_no_transfer_and_no_gi_write_no_over(groom, tmp_path):
    out, rep, _ = bake_cli(groom, tmp_path, "--frames", "1", "--no-transfer", name="off.usda")
    assert Sdf.Layer.FindOrOpen(str(out)).GetPrimAtPath(HAIR) is None
    reasons = {s["stage"]: s["reason"] for s in rep["frame_reports"][0]["skipped_stages"]}
    assert "stages.transfer = false" in reasons["transfer"]
    assert rep["params"]["stages"]["transfer"] is False
    out, rep, _ = bake_cli(groom, tmp_path, "--frames", "1", "--no-gi", name="nogi.usda")
    assert Sdf.Layer.FindOrOpen(str(out)).GetPrimAtPath(HAIR) is None
    reasons = {s["stage"]: s["reason"] for s in rep["frame_reports"][0]["skipped_stages"]}
    assert "GI" in reasons["transfer"]


def test_cli_flags_reach_the_core(groom, tmp_path):
    out, rep, _ = bake_cli(groom, tmp_path, "--frames", "1", "--transfer-k", "1", "--transfer-kernel", "smooth",
                           name="k1.usda")
    assert rep["params"]["transfer"] == {"k": 1, "kernel": "smooth", "same_prim": True, "curve_receivers": 0.0}
    stage = Usd.Stage.Open(str(out))
    pts = UsdGeom.Points(stage.GetPrimAtPath("/HairGI" + HAIR))
    p = np.asarray(pts.GetPointsAttr().Get(1.0), dtype=np.float64)
    ao_pts = np.asarray(UsdGeom.PrimvarsAPI(pts).GetPrimvar("ao").Get(1.0))
    cvs = np.asarray(UsdGeom.BasisCurves(stage.GetPrimAtPath(HAIR)).GetPointsAttr().Get(1.0), dtype=np.float64)
    ao_cv = _cv_primvar(stage, "ao", 1.0)
    # k = 1: every CV takes its nearest cloud point's value.
    nearest = ((cvs[:, None, :] - p[None, :, :]) ** 2).sum(-1).argmin(axis=1)
    assert np.mean(ao_cv == ao_pts[nearest]) > 0.99
    _, _, proc = bake_cli(groom, tmp_path, "--frames", "1", "--transfer-k", "0", name="k0.usda", check=2)
    assert "transfer.k" in proc.stderr


def test_invalid_curves_are_counted_and_non_finite_cvs_get_zero(fixtures_dir, tmp_path):
    src = fixtures_dir / "bad_inputs.usda"
    out, rep, _ = bake_cli(src, tmp_path, name="bad.usda")
    stage = Usd.Stage.Open(str(out))
    frame = rep["frame_reports"][0]
    st = {s["stage"]: s for s in frame["stages"]}["transfer"]
    n_invalid_cvs = 0
    scene = Usd.Stage.Open(str(src))
    for hp in frame["hair_prims"]:
        prim = UsdGeom.BasisCurves(scene.GetPrimAtPath(hp["prim"]))
        counts = np.maximum(np.asarray(prim.GetCurveVertexCountsAttr().Get()), 0)
        n_invalid_cvs += int(sum(counts[i] for i in hp["invalid_curves"]))
    assert st["stats"]["invalid_curve_cvs"] == n_invalid_cvs > 0
    # /Bad/NaNCV: curve 0 has a NaN CV (index 2), curve 1 an inf one (index 5).
    ao = np.asarray(UsdGeom.PrimvarsAPI(stage.GetPrimAtPath("/Bad/NaNCV")).GetPrimvar("ao").Get())
    assert len(ao) == 12 and np.all(np.isfinite(ao))
    assert ao[2] == 0.0 and ao[5] == 0.0
    assert st["stats"]["non_finite_cvs"] == 2


# ------------------------------------------------------------------ error against ground truth

N_SAMPLES = 256
N_RAYS = 256


def _curve_u_of_cvs(gt, h, curve, cvs):
    """Curve parameter of the curve point nearest each CV (dense sampling)."""
    u = np.linspace(0.0, 1.0, 257)
    pos, _ = gt.evaluate_curve(h.ctype, h.basis, h.wrap, h.cvs_world[curve], u)
    return u[((cvs[:, None, :] - pos[None, :, :]) ** 2).sum(-1).argmin(axis=1)]


def measure_error(groom, tmp_path, *extra):
    """Mean |ao − truth| of the baked points and of CVs of unbaked curves (frame 1);
    ``extra``: more bake flags. Used by the test below and for docs/transfer.md."""
    from hairgi import groundtruth as gt
    from hairgi import verify as hv

    out, rep, _ = bake_cli(groom, tmp_path, "--frames", "1", *extra, name="err.usda")
    plan_out, _, _ = bake_cli(groom, tmp_path, "--frames", "1", "--no-filter", "--no-fade", "--no-gi",
                              name="plan.usda")
    tc = Usd.TimeCode(1.0)
    plan_stage = Usd.Stage.Open(str(plan_out))
    baked_curves = set(np.asarray(UsdGeom.PrimvarsAPI(plan_stage.GetPrimAtPath("/HairGI" + HAIR))
                                  .GetPrimvar("hairgi:curveIndex").Get(tc)).tolist())
    stage = Usd.Stage.Open(str(out))
    cloud_prim = stage.GetPrimAtPath("/HairGI" + HAIR)
    p, n, ao, ci, u = hv._read_hair_frame(cloud_prim, tc)
    scene = gt.GroundTruthScene(Usd.Stage.Open(str(groom)), tc)
    h = scene.hair[HAIR][0]
    rng = np.random.default_rng(1)
    ph = hv._hash_text(HAIR)

    # The baked points' own error (as hairgi verify measures it).
    idx = np.sort(rng.permutation(len(p))[:N_SAMPLES])
    sid = np.array([int(gt.stream_id(ph, int(c), int(v))) for c, v in zip(ci[idx], u[idx].view(np.uint32))], dtype=np.uint64)
    truth, _ = scene.ambient_occlusion(p[idx], n[idx], N_RAYS, bias=scene.default_bias, stream_ids=sid,
                                       exclude=scene.own_strand(HAIR, ci[idx], u[idx].astype(np.float64)),
                                       reference=scene.strand_tangent(HAIR, ci[idx], u[idx].astype(np.float64)))
    err_points = np.abs(ao[idx] - truth).mean()

    # CVs of curves that were not baked: world positions, their curve, u on it.
    cv_ao = _cv_primvar(stage, "ao", tc)
    counts = h.counts
    starts = np.concatenate([[0], np.cumsum(counts)])
    unbaked = [c for c in range(len(counts)) if c not in baked_curves and h.cvs_world[c] is not None]
    assert len(unbaked) > 0.7 * len(counts)
    rows = np.array([(c, j) for c in unbaked for j in range(counts[c])])
    pick = rows[np.sort(rng.permutation(len(rows))[:N_SAMPLES])]
    cv_pos = np.array([h.cvs_world[c][j] for c, j in pick])
    cv_curve = pick[:, 0]
    cv_u = np.concatenate([_curve_u_of_cvs(gt, h, c, cv_pos[cv_curve == c]) for c in np.unique(cv_curve)])
    order = np.concatenate([np.nonzero(cv_curve == c)[0] for c in np.unique(cv_curve)])
    u_of = np.empty(len(pick))
    u_of[order] = cv_u
    # Their normal: the nearest cloud point's (the outward direction the cloud knows there).
    d2 = ((cv_pos[:, None, :] - p[None, :, :]) ** 2).sum(-1)
    nearest = d2.argmin(axis=1)
    depth = np.sqrt(d2[np.arange(len(pick)), nearest])
    cv_n = n[nearest]
    sid = np.array([int(gt.stream_id(ph, int(c), 1_000_000 + int(j))) for c, j in pick], dtype=np.uint64)
    truth_cv, _ = scene.ambient_occlusion(cv_pos, cv_n, N_RAYS, bias=scene.default_bias, stream_ids=sid,
                                          exclude=scene.own_strand(HAIR, cv_curve, u_of),
                                          reference=scene.strand_tangent(HAIR, cv_curve, u_of))
    ours = cv_ao[starts[cv_curve] + pick[:, 1]]
    err_cv = np.abs(ours - truth_cv)
    err_transfer = err_cv.mean()
    err_nearest = np.abs(ao[nearest] - truth_cv).mean()  # k = 1 by hand: the nearest cloud point's ao
    err_constant = np.abs(truth_cv - np.median(truth_cv)).mean()  # the best constant guess (L1)
    shallow = depth <= np.median(depth)
    numbers = {
        "baked_points_mae": float(err_points),
        "unbaked_cvs_mae": float(err_transfer),
        "unbaked_cvs_mae_shallow_half": float(err_cv[shallow].mean()),
        "unbaked_cvs_mae_deep_half": float(err_cv[~shallow].mean()),
        "unbaked_cvs_bias": float((ours - truth_cv).mean()),
        "best_constant_mae": float(err_constant),
        "nearest_point_mae": float(err_nearest),
        "median_depth": float(np.median(depth)),
        "transfer_seconds": rep["frame_reports"][0]["stages"][[s["stage"] for s in rep["frame_reports"][0]["stages"]].index("transfer")]["seconds"],
        "cvs": int(sum(hp["cvs"] for hp in rep["frame_reports"][0]["hair_prims"])),
    }
    return numbers


def test_transferred_ao_error_against_ground_truth(groom, tmp_path):
    """ao on CVs of curves that were not baked vs Embree ground truth: no worse
    than the 0.079 measured before the strand model (docs/transfer.md), far below
    the error of the best constant guess, and above the baked points' own error
    (the interpolation adds to it; since the strand model the points are within
    0.03, so the transfer, not the GI, is what limits the CVs)."""
    pytest.importorskip("embreex")
    numbers = measure_error(groom, tmp_path)
    print("transfer error:", json.dumps(numbers))
    assert numbers["unbaked_cvs_mae"] < 0.079, numbers
    assert numbers["unbaked_cvs_mae"] < 0.6 * numbers["best_constant_mae"], numbers
    assert numbers["baked_points_mae"] < numbers["unbaked_cvs_mae"], numbers


def test_instanced_hair_gets_no_over_and_is_reported(fixtures_dir, tmp_path):
    """/World/Instances/A and /B hold curves inside instances: an over cannot
    reach there; every other hair prim gets its primvars."""
    src = fixtures_dir / "all_bases.usda"
    out, rep, _ = bake_cli(src, tmp_path, name="bases.usda")
    layer = Sdf.Layer.FindOrOpen(str(out))
    stage = Usd.Stage.Open(str(out))
    frame = rep["frame_reports"][0]
    reasons = [s["reason"] for s in frame["skipped_stages"] if s["stage"] == "transfer"]
    written = 0
    for hp in frame["hair_prims"]:
        prim = stage.GetPrimAtPath(hp["prim"])
        if prim.IsInstanceProxy():
            assert layer.GetPrimAtPath(hp["prim"]) is None
            assert any(r.startswith(hp["prim"] + ": inside an instance") for r in reasons), reasons
        else:
            ao = np.asarray(UsdGeom.PrimvarsAPI(prim).GetPrimvar("ao").Get())
            assert len(ao) == hp["cvs"], hp["prim"]
            written += 1
    assert len(reasons) == 2 and written >= 10


def test_curve_receivers_gather_at_every_cv_when_asked(groom, tmp_path):
    """``--curve-receivers``: GI receivers on the curves themselves; at a
    ratio large enough for a stride of 1 every CV of a valid curve has its
    own, the report says how many, and the per-CV values are no longer the
    cloud's."""
    out0, rep0, _ = bake_cli(groom, tmp_path, "--frames", "1", name="off.usda")
    out, rep, _ = bake_cli(groom, tmp_path, "--frames", "1", "--curve-receivers", "16", name="on.usda")
    assert rep["params"]["transfer"]["curve_receivers"] == 16.0
    stages = {s["stage"]: s for s in rep["frame_reports"][0]["stages"]}
    cr = stages["transfer"]["stats"]["curve_receivers"]
    n_cvs = rep["frame_reports"][0]["hair_prims"][0]["cvs"]
    assert cr["stride"] == 1 and cr["receivers"] == n_cvs
    assert "curve_receivers" not in {s["stage"]: s for s in rep0["frame_reports"][0]["stages"]}["transfer"]["stats"]
    a0 = _cv_primvar(Usd.Stage.Open(str(out0)), "ao", 1.0)
    a1 = _cv_primvar(Usd.Stage.Open(str(out)), "ao", 1.0)
    assert a0.shape == a1.shape and np.isfinite(a1).all() and ((a1 >= 0) & (a1 <= 1)).all()
    assert np.mean(np.abs(a1 - a0)) > 0.01
    _, _, proc = bake_cli(groom, tmp_path, "--frames", "1", "--curve-receivers", "17", name="bad.usda", check=2)
    assert "transfer.curve_receivers" in proc.stderr
