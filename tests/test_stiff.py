"""Stiff and extreme scenes (tests/stiff_scenes.py), each baked end to end by the
``hairgi bake`` CLI; every test checks what the output or the report says, not
only that the run ended. Tolerances and measured times: docs/stiff.md."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from pxr import Usd, UsdGeom

import stiff_scenes as ss
from conftest import ROOT
from conftest import bake_cli as _bake_cli
from test_report_schema import REPORT, _errors

FAST = ("--threads", "2", "--no-progress")


def bake_cli(src, out_dir, *extra, **kw):
    """conftest.bake_cli, and the report must match schemas/report.schema.json."""
    out, rep, proc = _bake_cli(src, out_dir, *extra, **kw)
    assert rep is not None and _errors(REPORT, rep) == [], _errors(REPORT, rep)
    return out, rep, proc


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """Every stiff scene, written by running the generator as a script."""
    out = tmp_path_factory.mktemp("stiff_scenes")
    subprocess.run([sys.executable, str(ROOT / "tests" / "stiff_scenes.py"), str(out)], check=True,
                   capture_output=True, timeout=300)
    return out


# ---------------------------------------------------------------- reading the output


def read_points(out, hair_path):
    """The Points prim baked for ``hair_path`` as numpy arrays (default time), or None."""
    stage = Usd.Stage.Open(str(out))
    prim = stage.GetPrimAtPath("/HairGI" + hair_path)
    if not prim:
        return None
    pts = UsdGeom.Points(prim)
    api = UsdGeom.PrimvarsAPI(prim)

    def get(value, dtype, shape=None):
        if value is None:
            return None
        a = np.asarray(value, dtype=dtype)
        return a.reshape(shape) if shape else a

    def pv(name, dtype, shape=None):
        p = api.GetPrimvar(name)
        return get(p.Get(), dtype, shape) if p and p.HasAuthoredValue() else None

    return {
        "p": get(pts.GetPointsAttr().Get(), np.float64, (-1, 3)),
        "width": get(pts.GetWidthsAttr().Get(), np.float64),
        "normal": get(pts.GetNormalsAttr().Get(), np.float64, (-1, 3)) if pts.GetNormalsAttr().HasAuthoredValue() else None,
        "extent": get(pts.GetExtentAttr().Get(), np.float64),
        "curve": pv("hairgi:curveIndex", np.int64),
        "u": pv("hairgi:u", np.float64),
        "area": pv("hairgi:area", np.float64),
        "fade": pv("hairgi:fade", np.float64),
        "ao": pv("ao", np.float64),
        "indirect": pv("indirect", np.float64, (-1, 3)),
    }


def assert_all_finite(out):
    """Every float value the output layer authors is finite (hair and mesh overs)."""
    stage = Usd.Stage.Open(str(out))
    layer = stage.GetRootLayer()
    checked = 0
    for prim in stage.Traverse():
        if not layer.GetPrimAtPath(prim.GetPath()):
            continue  # only what our layer authors
        for attr in prim.GetAuthoredAttributes():
            spec = layer.GetPropertyAtPath(attr.GetPath())
            if spec is None:
                continue
            value = attr.Get()
            if value is None or isinstance(value, (str, bool)) or not hasattr(value, "__len__"):
                continue
            a = np.asarray(value)
            if a.dtype.kind == "f":
                assert np.isfinite(a).all(), f"{attr.GetPath()} has non-finite values"
                checked += 1
    return checked


def frame0(rep):
    return rep["frame_reports"][0]


def stage_stats(rep, name):
    for s in frame0(rep)["stages"]:
        if s["stage"] == name:
            return s.get("stats") or {}
    raise AssertionError(f"stage {name} did not run: {[s['stage'] for s in frame0(rep)['stages']]}")


def skipped(rep):
    return {s["stage"]: s["reason"] for s in frame0(rep)["skipped_stages"]}


def summary(rep, prim):
    return {h["prim"]: h for h in frame0(rep)["hair_prims"]}[prim]


def assert_shaded(d):
    """AO in [0, 1] and unit normals, on every point."""
    assert d["ao"] is not None and len(d["ao"]) == len(d["p"])
    assert np.all((d["ao"] >= 0) & (d["ao"] <= 1)), (d["ao"].min(), d["ao"].max())
    assert np.allclose(np.linalg.norm(d["normal"], axis=1), 1.0, atol=1e-4)


def authored_curves(src, path):
    """(type, basis, wrap, list of CV arrays) of a BasisCurves prim."""
    stage = Usd.Stage.Open(str(src))
    c = UsdGeom.BasisCurves(stage.GetPrimAtPath(path))
    counts = list(c.GetCurveVertexCountsAttr().Get())
    pts = np.asarray(c.GetPointsAttr().Get(), np.float64)
    starts = np.concatenate([[0], np.cumsum(counts)])
    cvs = [pts[starts[i]:starts[i + 1]] for i in range(len(counts))]
    return c.GetTypeAttr().Get(), c.GetBasisAttr().Get(), c.GetWrapAttr().Get(), cvs


# ---------------------------------------------------------------- an independent curve evaluator
# The UsdGeomBasisCurves schema's bases, written out as weights of the 4 CVs of a
# segment: the reference the baked positions are checked against.


def _weights(basis, t):
    s = 1.0 - t
    if basis == "bezier":
        return np.array([s ** 3, 3 * t * s * s, 3 * t * t * s, t ** 3])
    if basis == "bspline":
        return np.array([s ** 3, 3 * t ** 3 - 6 * t ** 2 + 4, -3 * t ** 3 + 3 * t ** 2 + 3 * t + 1, t ** 3]) / 6.0
    if basis == "catmullRom":
        return 0.5 * np.array([-t ** 3 + 2 * t ** 2 - t, 3 * t ** 3 - 5 * t ** 2 + 2,
                               -3 * t ** 3 + 4 * t ** 2 + t, t ** 3 - t ** 2])
    raise ValueError(basis)


def evaluate(type_, basis, wrap, cvs, u):
    """Position (or any vertex value) of one curve at parameter u in [0, 1], per the schema:
    segment k of n covers [k/n, (k+1)/n]; periodic wraps CV indices; pinned B-spline and
    Catmull-Rom add phantom CVs 2 P0 - P1 and 2 P[n-1] - P[n-2]; pinned Bezier and linear
    are nonperiodic."""
    cvs = np.asarray(cvs, np.float64)
    n = len(cvs)
    periodic = wrap == "periodic"
    if type_ == "linear":
        segs = n if periodic else n - 1
        k = min(int(u * segs), segs - 1)
        t = u * segs - k
        return cvs[k % n] * (1 - t) + cvs[(k + 1) % n] * t
    vstep = 3 if basis == "bezier" else 1
    if periodic:
        segs = n // vstep
    elif wrap == "pinned" and basis != "bezier":
        cvs = np.concatenate([[2 * cvs[0] - cvs[1]], cvs, [2 * cvs[-1] - cvs[-2]]])
        segs = n - 1
    else:
        segs = (n - 4) // vstep + 1
    k = min(int(u * segs), segs - 1)
    t = u * segs - k
    four = np.array([cvs[(k * vstep + j) % len(cvs)] for j in range(4)])
    return np.tensordot(_weights(basis, t), four, axes=1)


# ================================================================== the cases


def test_zero_length_and_coincident_cvs(scenes, tmp_path):
    """Zero-length curves give no point and are counted; the good ones, the cusp one
    included, are all baked; no NaN anywhere."""
    out, rep, _ = bake_cli(scenes / "degenerate.usda", tmp_path, *FAST, "--curve-fraction", "1",
                           "--spacing", "0.1", "--radius", "0.5")
    bake = stage_stats(rep, "bake")
    assert bake["curves_degenerate"] == len(ss.DEGENERATE_ZERO) + ss.ALLZERO_N, bake
    # Each is named with its prim and curve, like the curves validation skips.
    zero = [(w["prim"], w["curve"]) for f in rep["frame_reports"] for w in f["warnings"] if "zero length" in w["message"]]
    assert sorted(zero) == sorted([("/World/Hair", c) for c in ss.DEGENERATE_ZERO] + [("/World/AllZero", c) for c in range(ss.ALLZERO_N)]), zero
    assert summary(rep, "/World/Hair")["curves"] == ss.DEGENERATE_N
    hair = read_points(out, "/World/Hair")
    good = set(range(ss.DEGENERATE_N)) - set(ss.DEGENERATE_ZERO)
    assert set(hair["curve"].tolist()) == good
    assert ss.DEGENERATE_REPEATED in good
    assert_shaded(hair)
    empty = read_points(out, "/World/AllZero")
    assert empty is not None and len(empty["p"]) == 0
    assert assert_all_finite(out) > 5


def test_curves_with_one_or_two_cvs(scenes, tmp_path):
    """Linear with 2 CVs and pinned cubic with 2 CVs are valid and baked on the segment;
    every curve with too few CVs is reported with prim, attribute and curve index."""
    src = scenes / "few_cvs.usda"
    out, rep, _ = bake_cli(src, tmp_path, *FAST, "--no-filter", "--no-gi", "--curve-fraction", "1",
                           "--spacing", "0.05")
    warnings = frame0(rep)["warnings"]
    for prim, bad in ss.FEW_INVALID.items():
        mine = [w for w in warnings if w["prim"] == prim]
        assert sorted(w["curve"] for w in mine) == bad, (prim, mine)
        assert all(w["attribute"] == "curveVertexCounts" and "CVs" in w["message"] for w in mine), mine
        s = summary(rep, prim)
        assert s["invalid_curves"] == bad
        assert s["valid_curves"] == s["curves"] - len(bad)
        d = read_points(out, prim)
        assert set(d["curve"].tolist()) == set(range(s["curves"])) - set(bad), prim
    # 2-CV curves are the straight segment P0 -> P1, uniform in u.
    for prim, index in (("/World/Linear", 0), ("/World/Linear", 2), ("/World/Pinned", 0), ("/World/Pinned", 1)):
        _, _, _, cvs = authored_curves(src, prim)
        a, b = cvs[index]
        d = read_points(out, prim)
        sel = d["curve"] == index
        assert sel.sum() >= 10
        expected = a + d["u"][sel, None] * (b - a)
        assert np.abs(d["p"][sel] - expected).max() < 1e-4, (prim, index)


def test_single_curve_is_forced_and_shaded(scenes, tmp_path):
    """A prim with one curve is baked whatever the 15% hash says (the smallest hash is
    forced in). A lone strand is a sparse cloud (src/filter/mod.rs, default_radius): no
    point is interior and thinning merges only points closer than half the bake's
    spacing, so it keeps its points, and all the area."""
    out, rep, _ = bake_cli(scenes / "single.usda", tmp_path, *FAST)
    bake = stage_stats(rep, "bake")
    assert bake["curves_chosen"] == 1 and bake["curves_baked"] == 1, bake
    filt = stage_stats(rep, "filter")
    assert filt["radius_is_default"] and filt["n_interior"] == 0, filt
    assert filt["sparse_weight"] == 1.0 and filt["n_out"] >= 0.9 * filt["n_in"], filt
    assert filt["n_out"] + filt["n_thinned"] == filt["n_in"] == rep["plan"]["n_points"]
    assert abs(filt["area_out"] - filt["area_in"]) <= 1e-6 * filt["area_in"]
    d = read_points(out, "/World/Curve")
    assert len(d["p"]) == filt["n_out"] >= 5
    assert set(d["curve"].tolist()) == {0}
    assert d["u"].min() < 0.1 and d["u"].max() > 0.9
    assert abs(d["area"].sum() - filt["area_in"]) <= 1e-4 * filt["area_in"]
    assert_shaded(d)
    # One strand alone in the world: its own neighbours are nearly edge-on, it is almost open.
    assert d["ao"].max() < 0.2, d["ao"].max()
    assert "fade" in skipped(rep)


def test_empty_stage(scenes, tmp_path):
    """Exit 0, a valid layer with an empty /HairGI scope, and a report that says why
    nothing was computed."""
    out, rep, proc = bake_cli(scenes / "empty.usda", tmp_path, *FAST)
    stage = Usd.Stage.Open(str(out))
    root = stage.GetPrimAtPath("/HairGI")
    assert root.IsA(UsdGeom.Scope) and list(root.GetChildren()) == []
    assert stage.GetDefaultPrim().GetPath() == "/World"
    f = frame0(rep)
    assert f["hair_prims"] == [] and f["skipped_prims"] == []
    reasons = skipped(rep)
    assert "nothing to shade" in reasons["gi"]
    assert "no hair points" in reasons["filter"]
    assert "fade" in reasons
    assert "skipped gi" in proc.stdout


def test_meshes_but_no_curves(scenes, tmp_path):
    """Fade is skipped for want of hair points; the meshes still get AO: the top of the
    sphere is open, its bottom faces the ground 0.5 below."""
    out, rep, _ = bake_cli(scenes / "meshes_only.usda", tmp_path, *FAST)
    reasons = skipped(rep)
    assert "no hair points" in reasons["fade"], reasons
    stage = Usd.Stage.Open(str(out))
    sphere = stage.GetPrimAtPath("/World/Sphere")
    ao = np.asarray(UsdGeom.PrimvarsAPI(sphere).GetPrimvar("ao").Get())
    y = np.asarray(UsdGeom.Mesh(sphere).GetPointsAttr().Get())[:, 1]
    assert len(ao) == len(y) and np.all((ao >= 0) & (ao <= 1))
    assert ao[np.argmax(y)] < 0.05, ao[np.argmax(y)]
    assert ao[np.argmin(y)] > 0.5, ao[np.argmin(y)]
    assert assert_all_finite(out) > 0


def test_curves_but_no_meshes(scenes, tmp_path):
    out, rep, _ = bake_cli(scenes / "curves_only.usda", tmp_path, *FAST)
    reasons = skipped(rep)
    assert "no collision meshes" in reasons["fade"], reasons
    d = read_points(out, "/World/Hair")
    assert d["fade"] is None
    assert_shaded(d)


def _keyed(d, ids=None):
    """{(curve identity, u): row index}."""
    curve = d["curve"] if ids is None else np.asarray(ids)[d["curve"]]
    return {(int(c), float(u)): i for i, (c, u) in enumerate(zip(curve, d["u"]))}


# Tolerances of the offset / scale comparisons (docs/stiff.md). The filter radius is
# fixed (1 unit, scaled with the scene) so that the cloud is dense (~1300 points).
OFFSET_AO_TOL = 1e-6          # measured: bit-identical
SCALE_MATCHED = 0.97          # share of points kept by both runs (measured 0.983)
SCALE_AO_TOL = 5e-3           # max |d ao| on matched points and mesh vertices (measured 1.8e-3)
SCALE_AO_MEAN_TOL = 5e-4      # mean |d ao| (measured 6e-5)
GROOM_ARGS = ("--resolution", "960x540")
HAIR, SPHERE = "/World/Rig/Hair", "/World/Rig/Sphere"


def _mesh_ao(out, path):
    stage = Usd.Stage.Open(str(out))
    return np.asarray(UsdGeom.PrimvarsAPI(stage.GetPrimAtPath(path)).GetPrimvar("ao").Get(), np.float64)


@pytest.fixture(scope="module")
def groom_base(scenes, tmp_path_factory):
    out, rep, _ = bake_cli(scenes / "groom.usda", tmp_path_factory.mktemp("groom_base"), *FAST, *GROOM_ARGS,
                           "--radius", "1")
    return read_points(out, HAIR), _mesh_ao(out, SPHERE), rep


def _match(base, other, du_max=1e-5):
    """Row pairs (base, other) of the same curve with u within du_max."""
    pairs = []
    for i in range(len(base["u"])):
        rows = np.flatnonzero(other["curve"] == base["curve"][i])
        if len(rows):
            j = rows[np.argmin(np.abs(other["u"][rows] - base["u"][i]))]
            if abs(other["u"][j] - base["u"][i]) <= du_max:
                pairs.append((i, j))
    return np.array(pairs).reshape(-1, 2)


def test_offset_by_1e5_matches(scenes, tmp_path, groom_base):
    """The groom and its camera moved by (1e5, 1e5, 1e5): the same points, the same AO
    on hair and mesh (the core works about a local origin in f64, usd_bridge/src/lib.rs)."""
    base, base_mesh, _ = groom_base
    out, rep, _ = bake_cli(scenes / "groom_offset.usda", tmp_path, *FAST, *GROOM_ARGS, "--radius", "1")
    other = read_points(out, HAIR)
    assert len(base["p"]) > 1000
    kb, ko = _keyed(base), _keyed(other)
    assert kb.keys() == ko.keys(), "the same points must be baked"
    ib = np.array([kb[k] for k in kb])
    io = np.array([ko[k] for k in kb])
    # float3 points near 1e5 are stored to their f32 spacing, 1/128.
    assert np.abs(other["p"][io] - np.array(ss.OFFSET) - base["p"][ib]).max() <= 1.0 / 128
    assert np.abs(other["ao"][io] - base["ao"][ib]).max() <= OFFSET_AO_TOL
    assert np.abs(_mesh_ao(out, SPHERE) - base_mesh).max() <= OFFSET_AO_TOL


def test_scaled_by_1e_4_matches(scenes, tmp_path, groom_base):
    """The groom, camera and sphere scaled by 1e-4 (the scene-unit parameters scaled
    with it: --radius, --bias): the same points up to f32 rounding, AO within tolerance."""
    base, base_mesh, base_rep = groom_base
    bias = base_rep["params"]["gi"]["bias"] * ss.SCALE
    out, rep, _ = bake_cli(scenes / "groom_scaled.usda", tmp_path, *FAST, *GROOM_ARGS, "--bias", repr(bias),
                           "--radius", repr(ss.SCALE))
    other = read_points(out, HAIR)
    assert abs(len(other["p"]) - len(base["p"])) <= (1 - SCALE_MATCHED) * len(base["p"])
    pairs = _match(base, other)
    assert len(pairs) >= SCALE_MATCHED * len(base["p"]), (len(pairs), len(base["p"]))
    ib, io = pairs[:, 0], pairs[:, 1]
    assert np.abs(other["p"][io] / ss.SCALE - base["p"][ib]).max() < 1e-3
    dao = np.abs(other["ao"][io] - base["ao"][ib])
    assert dao.max() <= SCALE_AO_TOL and dao.mean() <= SCALE_AO_MEAN_TOL, (dao.max(), dao.mean())
    assert np.abs(_mesh_ao(out, SPHERE) - base_mesh).max() <= SCALE_AO_TOL


def test_curves_inside_and_touching_a_closed_mesh(scenes, tmp_path):
    """Inside a closed mesh: fade 0, the points leave the cloud. Touching: fade rises from
    0 at the surface to 1 at the fade distance; finite, in range."""
    # R = 0.3: thinning (0.1 R) keeps the 0.1 spacing, and lone strands are never interior.
    out, rep, _ = bake_cli(scenes / "inside_mesh.usda", tmp_path, *FAST, "--curve-fraction", "1",
                           "--spacing", "0.1", "--fade-distance", "1", "--radius", "0.3")
    filt, fade = stage_stats(rep, "filter"), stage_stats(rep, "fade")
    assert filt["n_interior"] == 0 and filt["n_thinned"] == 0, filt
    assert fade["points_inside"] >= 50 and fade["faded_fully"] >= fade["points_inside"], fade
    inside = read_points(out, "/World/Inside")
    assert inside is not None and len(inside["p"]) == 0
    touch = read_points(out, "/World/Touching")
    assert len(touch["p"]) >= 100
    assert_shaded(touch)
    f = touch["fade"]
    assert np.all(np.isfinite(f)) and np.all((f > 0) & (f <= 1))
    d = np.linalg.norm(touch["p"], axis=1) - ss.INSIDE_SPHERE_R  # height above the sphere
    assert np.all(f[d > 1.0 + 1e-3] == 1.0)
    near = d < 0.5
    assert near.any() and np.all(f[near] < 1.0)
    order = np.argsort(d)
    assert np.all(np.diff(f[order]) >= -0.02), "fade must grow with the distance to the surface"
    far = read_points(out, "/World/Far")
    assert np.all(far["fade"] == 1.0)
    assert assert_all_finite(out) > 5


def test_dense_clump_in_one_radius(scenes, tmp_path):
    """10,000 CVs inside one filter radius: a volume, so its interior is dropped (the
    volume rule, docs/filter.md); the kept shell has finite unit normals pointing out."""
    args = (*FAST, "--curve-fraction", "1", "--spacing", "0.05", "--radius", str(ss.CLUMP_R))
    raw_out, _, _ = bake_cli(scenes / "dense_clump.usda", tmp_path, *args, "--no-filter", "--no-gi", name="raw.usda")
    out, rep, _ = bake_cli(scenes / "dense_clump.usda", tmp_path, *args)
    assert summary(rep, "/World/Clump")["cvs"] == ss.CLUMP_CURVES * ss.CLUMP_CVS
    filt = stage_stats(rep, "filter")
    assert filt["n_in"] >= 5000, filt
    # Every point has every other within R (evaluated points see all n - 1).
    assert filt["mean_neighbours"] == filt["n_in"] - 1, filt
    assert filt["n_interior"] > 0 and filt["n_out"] > 0, filt
    assert abs(filt["area_out"] - (filt["area_in"] - filt["area_interior"])) <= 1e-6 * filt["area_in"]
    d = read_points(out, "/World/Clump")
    assert len(d["p"]) == filt["n_out"]
    assert np.all(np.isfinite(d["normal"]))
    assert_shaded(d)
    r = d["p"] - np.array(ss.CLUMP_CENTRE)
    dist = np.linalg.norm(r, axis=1)
    outer = dist > 0.5 * ss.CLUMP_BALL_R
    outward = np.einsum("ij,ij->i", d["normal"][outer], r[outer] / dist[outer, None]) > 0
    assert outer.sum() > 10 and outward.mean() > 0.9, outward.mean()
    # The interior dropped is the core: baked points there, none kept.
    raw = read_points(raw_out, "/World/Clump")
    assert len(raw["p"]) == filt["n_in"]
    core = 0.05
    assert (np.linalg.norm(raw["p"] - np.array(ss.CLUMP_CENTRE), axis=1) < core).sum() >= 10
    assert dist.min() > core, dist.min()


def test_zero_widths(scenes, tmp_path):
    """Widths 0: written as 0, no area, so the hair occludes nothing: the ground under
    it stays open. Nothing non-finite."""
    out, rep, _ = bake_cli(scenes / "widths_zero.usda", tmp_path, *FAST, "--curve-fraction", "1",
                           "--spacing", "0.1")
    d = read_points(out, "/World/Hair")
    assert len(d["p"]) > 0
    assert np.all(d["width"] == 0) and np.all(d["area"] == 0)
    assert_shaded(d)
    stage = Usd.Stage.Open(str(out))
    ground = np.asarray(UsdGeom.PrimvarsAPI(stage.GetPrimAtPath("/World/Ground")).GetPrimvar("ao").Get())
    assert np.all(ground == 0), ground
    assert assert_all_finite(out) > 5


def test_huge_widths(scenes, tmp_path):
    """Widths 1000 on 4-unit strands. The default fade distance is 20 mean widths
    (src/fade.rs), 20,000 here, so every point is "near" the ground and fades out: the
    report says so. With an explicit fade distance the points stay: widths written as
    authored, finite everywhere, AO in [0, 1], the extent covers the half width, and the
    hair's AO is the ray-traced truth's."""
    args = (*FAST, "--curve-fraction", "1", "--spacing", "0.1")
    out, rep, _ = bake_cli(scenes / "widths_huge.usda", tmp_path, *args, name="default_fade.usda")
    fade = stage_stats(rep, "fade")
    assert fade["distance"] == pytest.approx(20 * ss.HUGE_WIDTH) and fade["distance_source"] == "meanWidth", fade
    assert fade["points_in"] > 0 and fade["points_out"] == 0 and fade["faded_fully"] == fade["points_in"], fade
    assert len(read_points(out, "/World/Hair")["p"]) == 0
    faded = [w for f in rep["frame_reports"] for w in f["warnings"] if "every hair point faded out" in w["message"]]
    assert faded and faded[0]["attribute"] == "distance", rep["frame_reports"][0]["warnings"]
    out, rep, _ = bake_cli(scenes / "widths_huge.usda", tmp_path, *args, "--fade-distance", "1")
    d = read_points(out, "/World/Hair")
    assert len(d["p"]) > 0
    assert np.all(d["width"] == ss.HUGE_WIDTH)
    assert np.all(np.isfinite(d["area"])) and np.all(d["area"] > 0)
    assert_shaded(d)
    ext = d["extent"]
    assert np.all(ext[0] <= d["p"].min(axis=0) - ss.HUGE_WIDTH / 2 + 1e-3)
    assert np.all(ext[1] >= d["p"].max(axis=0) + ss.HUGE_WIDTH / 2 - 1e-3)
    # Strands 1000 wide on 4-unit strands overlap: every hair point lies inside its
    # neighbours' tubes, and a ray leaving a strand it starts in is not occluded by it
    # (as in the ray-traced truth), so the hair occludes itself only where a strand's
    # tube does not hold the point. What the AO is, is what the ray tracer says.
    assert 0.05 < d["ao"].mean() < 0.95, d["ao"].mean()
    assert assert_all_finite(out) > 5
    pytest.importorskip("embreex", reason="the truth needs embreex")
    out, rep, _ = bake_cli(scenes / "widths_huge.usda", tmp_path, *args, "--fade-distance", "1", "--verify", "200",
                           "--verify-rays", "512", name="verified.usda")
    hair = rep["verify"]["overall"]["hair"]
    assert hair["n"] > 50 and hair["mae"] < 0.05 and abs(hair["bias"]) < 0.04, hair


def test_nan_and_inf_cvs_in_one_curve_of_many(scenes, tmp_path):
    """The bad curve is dropped and reported (prim, `points`, curve index); every other
    curve's points, normals, fade and AO are those of the scene without the bad curve.
    Curves are matched by their authored `primvars:id` (the identity the selection hash
    uses, src/bake.rs), since the curve index shifts once the bad curve is removed. The
    bad curve also has a finite CV at 1e30: it must not move the local origin (it did,
    rounding every other curve away: usd_bridge/src/lib.rs, choose_origin)."""
    args = (*FAST, "--curve-fraction", "0.5")
    bad_out, bad_rep, _ = bake_cli(scenes / "nan_curve.usda", tmp_path, *args, name="bad.usda")
    clean_out, clean_rep, _ = bake_cli(scenes / "nan_curve_clean.usda", tmp_path, *args, name="clean.usda")
    mine = [w for w in frame0(bad_rep)["warnings"] if w["prim"] == "/World/Hair"]
    assert mine and all(w["attribute"] == "points" and w["curve"] == ss.NAN_BAD for w in mine), mine
    s = summary(bad_rep, "/World/Hair")
    assert s["invalid_curves"] == [ss.NAN_BAD] and s["valid_curves"] == ss.NAN_N - 1
    assert not [w for w in frame0(clean_rep)["warnings"] if w["prim"] == "/World/Hair"]
    assert bad_rep["plan"]["origin"] == clean_rep["plan"]["origin"]

    clean_ids = [x for i, x in enumerate(ss.NAN_IDS) if i != ss.NAN_BAD]
    bad, clean = read_points(bad_out, "/World/Hair"), read_points(clean_out, "/World/Hair")
    kb, kc = _keyed(bad, ss.NAN_IDS), _keyed(clean, clean_ids)
    assert kb.keys() == kc.keys()
    chosen = {c for c, _ in kb}
    assert 5 < len(chosen) < ss.NAN_N - 1, "the hash, not the fraction, chooses"
    assert ss.NAN_IDS[ss.NAN_BAD] not in chosen
    ib = np.array([kb[k] for k in kb])
    ic = np.array([kc[k] for k in kb])
    for key in ("p", "width", "area", "normal", "fade", "ao"):
        assert np.array_equal(bad[key][ib], clean[key][ic]), key
    assert assert_all_finite(bad_out) > 5


def test_periodic_and_pinned_curves_of_every_basis(scenes, tmp_path):
    """Baked points lie on the curve at their u (schema evaluation, independent of the
    core); periodic curves close with no gap; pinned curves reach both end CVs."""
    src = scenes / "wraps.usda"
    spacing = 0.05
    out, rep, _ = bake_cli(src, tmp_path, *FAST, "--no-filter", "--no-gi", "--curve-fraction", "1",
                           "--spacing", str(spacing))
    for name, type_, basis, wrap, counts in ss.WRAP_BASES:
        path = "/World/Wraps/" + name
        t, b, w, cvs = authored_curves(src, path)
        assert (t, b, w) == (type_, basis, wrap)
        d = read_points(out, path)
        assert set(d["curve"].tolist()) == set(range(len(counts))), name
        for i, curve in enumerate(cvs):
            sel = np.flatnonzero(d["curve"] == i)
            sel = sel[np.argsort(d["u"][sel])]
            p, u = d["p"][sel], d["u"][sel]
            expected = np.array([evaluate(t, b, w, curve, x) for x in u])
            err = np.linalg.norm(p - expected, axis=1).max()
            assert err < 1e-4, (name, i, err)
            gaps = np.linalg.norm(np.diff(p, axis=0), axis=1)
            typical = np.median(gaps)
            assert gaps.max() < 1.5 * typical, (name, i, gaps.max(), typical)
            if wrap == "periodic":
                assert np.allclose(evaluate(t, b, w, curve, 0.0), evaluate(t, b, w, curve, 1.0), atol=1e-6)
                closing = np.linalg.norm(p[0] - p[-1])
                assert closing < 1.5 * typical, (name, i, closing, typical)
            else:
                assert np.linalg.norm(p[0] - curve[0]) < spacing, (name, i)
                assert np.linalg.norm(p[-1] - curve[-1]) < spacing, (name, i)


def test_every_widths_interpolation(scenes, tmp_path):
    """Written widths are the authored ones at each point's (curve, u): constant and a
    single value without interpolation everywhere, uniform per curve, varying linear
    between segment ends, vertex through the curve's basis. faceVarying is not defined
    for curves: reported on `widths`, the default width is written."""
    src = scenes / "widths_interp.usda"
    out, rep, _ = bake_cli(src, tmp_path, *FAST, "--no-filter", "--no-gi", "--curve-fraction", "1",
                           "--spacing", "0.1")
    warnings = frame0(rep)["warnings"]
    for kind in ss.WIDTH_PRIMS:
        path = "/World/Widths/" + kind
        t, b, w, cvs = authored_curves(src, path)
        values = ss.width_values(kind).astype(np.float64)
        d = read_points(out, path)
        assert set(d["curve"].tolist()) == set(range(len(ss.WIDTH_COUNTS)))
        expected = []
        for c, u in zip(d["curve"], d["u"]):
            if kind in ("Constant", "Single"):
                expected.append(values[0])
            elif kind == "Uniform":
                expected.append(values[c])
            elif kind == "Varying":
                m = ss.WIDTH_COUNTS[c] - 3 + 1
                own = values[c * m:(c + 1) * m]
                expected.append(np.interp(u, np.linspace(0, 1, m), own))
            elif kind == "Vertex":
                start = sum(ss.WIDTH_COUNTS[:c])
                own = values[start:start + ss.WIDTH_COUNTS[c]]
                expected.append(evaluate(t, b, w, own[:, None], u)[0])
            else:
                expected.append(ss.DEFAULT_WIDTH)
        err = np.abs(d["width"] - np.array(expected)).max()
        assert err < 1e-6, (kind, err)
        mine = [x for x in warnings if x["prim"] == path]
        if kind == "FaceVarying":
            assert mine and mine[0]["attribute"] == "widths" and "faceVarying" in mine[0]["message"], mine
        else:
            assert mine == [], mine


def test_the_scene_script_is_deterministic(scenes, tmp_path):
    """The generator writes the same bytes every run (fixed seeds), one file per writer."""
    subprocess.run([sys.executable, str(ROOT / "tests" / "stiff_scenes.py"), str(tmp_path)], check=True,
                   capture_output=True, timeout=300)
    names = sorted(p.name for p in scenes.glob("*.usda"))
    assert len(names) == len(ss.SCENES)
    assert names == sorted(p.name for p in tmp_path.glob("*.usda"))
    for name in names:
        assert (scenes / name).read_bytes() == (tmp_path / name).read_bytes(), name
