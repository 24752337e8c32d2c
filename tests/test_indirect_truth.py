"""The ray-traced truth of ``indirect`` (hairgi.bounce): analytic cases on both
backends, native against tubes on hair; and ``hairgi verify``'s indirect and
per-CV scores on a real bake (they catch broken values)."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdShade, Vt

from hairgi import bounce
from hairgi import groundtruth as gt
from hairgi import native_curves as nc
from hairgi import verify as hv

from conftest import ROOT, bake_cli


def _native_or_skip():
    try:
        nc.load()
    except nc.NativeUnavailable as exc:
        pytest.skip(f"native round-curve truth unavailable: {exc}")


def _scene(backend, stage, t=Usd.TimeCode.Default()):
    if backend == "native":
        _native_or_skip()
        return nc.NativeCurvesScene(stage, t)
    pytest.importorskip("embreex")
    return gt.GroundTruthScene(stage, t)


def _plane_stage(albedo=(0.8, 0.1, 0.1), half=100.0, light_dir=(0.0, 0.0, -1.0), intensity=1.0, material=False,
                 angle=0.0):
    """A square plane z = 0 of half-side ``half`` with ``albedo``, under one DistantLight
    shining along ``light_dir``."""
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    m = UsdGeom.Mesh.Define(stage, "/World/Plane")
    m.CreatePointsAttr([(-half, -half, 0), (half, -half, 0), (half, half, 0), (-half, half, 0)])
    m.CreateFaceVertexCountsAttr([4])
    m.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    if material:
        mat = UsdShade.Material.Define(stage, "/World/Mat")
        sh = UsdShade.Shader.Define(stage, "/World/Mat/Surf")
        sh.CreateIdAttr("UsdPreviewSurface")
        sh.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*albedo))
        mat.CreateSurfaceOutput().ConnectToSource(sh.ConnectableAPI(), "surface")
        UsdShade.MaterialBindingAPI.Apply(m.GetPrim()).Bind(mat)
    else:
        m.CreateDisplayColorAttr([Gf.Vec3f(*albedo)])
    light = UsdLux.DistantLight.Define(stage, "/World/Sun")
    light.CreateIntensityAttr(intensity)
    light.CreateAngleAttr(angle)
    # The light shines along its local -Z: rotate +Z onto -light_dir.
    d = -np.asarray(light_dir, dtype=float)
    d /= np.linalg.norm(d)
    rot = Gf.Rotation(Gf.Vec3d(0, 0, 1), Gf.Vec3d(*d))
    UsdGeom.Xformable(light).AddTransformOp().Set(Gf.Matrix4d().SetRotate(rot))
    return stage


@pytest.mark.parametrize("backend", ["native", "tubes"])
@pytest.mark.parametrize("material", [False, True])
def test_red_plane_under_a_white_sun(backend, material):
    """A receiver at height h facing a lit red plane sees its radiance ρ E / π
    over the fraction of its cosine hemisphere the plane covers (≈ 1: a plane
    100 h across)."""
    rho = np.array([0.8, 0.1, 0.1])
    theta = math.radians(30)
    ld = (math.sin(theta), 0.0, -math.cos(theta))
    stage = _plane_stage(tuple(rho), light_dir=ld, intensity=2.0, material=material)
    scene = _scene(backend, stage)
    lights = bounce.read_lights(stage, Usd.TimeCode.Default())
    assert len(lights) == 1
    h = 1.0
    pts = np.array([[0.0, 0.0, h], [3.0, -2.0, h]])
    nrm = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0]])
    ind, se = bounce.indirect(scene, lights, pts, nrm, 256, seed=3)
    a = 100.0
    # Cosine-weighted fraction of the hemisphere a square of half-side a at distance h covers: above
    # that of its inscribed disc, a² / (a² + h²).
    cover = a * a / (a * a + h * h)
    expect = rho * 2.0 * math.cos(theta) / math.pi
    assert np.all(ind >= expect * cover - 1e-4) and np.all(ind <= expect + 1e-4), (ind, expect)
    # Every ray hits the plane and every hit is lit (no shadow): no noise.
    assert np.all(se < 1e-4)
    if backend == "native":
        scene.close()


@pytest.mark.parametrize("backend", ["native", "tubes"])
def test_unoccluded_receiver_sees_no_bounce(backend):
    stage = _plane_stage()
    scene = _scene(backend, stage)
    lights = bounce.read_lights(stage, Usd.TimeCode.Default())
    ind, se = bounce.indirect(scene, lights, np.array([[0.0, 0.0, 1.0]]), np.array([[0.0, 0.0, 1.0]]), 128)
    assert np.all(ind == 0) and np.all(se == 0)


@pytest.mark.parametrize("backend", ["native", "tubes"])
def test_shadowed_plane_gives_less(backend):
    """An opaque square between the sun and the plane: the bounce under it drops
    by the shadowed fraction (a square of half-side 1 at height 2 over a
    receiver at height 1: a known fraction of the receiver's view is dark)."""
    stage = _plane_stage()
    occ = UsdGeom.Mesh.Define(stage, "/World/Roof")
    occ.CreatePointsAttr([(-1, -1, 3), (1, -1, 3), (1, 1, 3), (-1, 1, 3)])
    occ.CreateFaceVertexCountsAttr([4])
    occ.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    scene = _scene(backend, stage)
    lights = bounce.read_lights(stage, Usd.TimeCode.Default())
    ind, _ = bounce.indirect(scene, lights, np.array([[0.0, 0.0, 1.0]]), np.array([[0.0, 0.0, -1.0]]), 4096, seed=1)
    # The shadow on z = 0 is the square of half-side 1 (the sun is overhead); seen
    # from h = 1 its cosine-weighted share: the form factor of a square of side 2
    # at distance 1, parallel and centred.
    x = 1.0
    share = (2 / math.pi) * (2 * x / math.sqrt(1 + x * x) * math.atan(x / math.sqrt(1 + x * x)))
    full = 0.8 / math.pi * (1 - 1e-4)
    expect = full * (1 - share)
    assert abs(ind[0, 0] - expect) < 4 * math.sqrt(full * full * share * (1 - share) / 4096) + 1e-3, (ind[0, 0], expect)


def _sphere_light_stage():
    stage = _plane_stage(intensity=0.0)
    s = UsdLux.SphereLight.Define(stage, "/World/Bulb")
    s.CreateRadiusAttr(0.5)
    s.CreateIntensityAttr(3.0)
    UsdGeom.Xformable(s).AddTranslateOp().Set(Gf.Vec3d(0, 0, 4))
    dome = UsdLux.DomeLight.Define(stage, "/World/Sky")
    dome.CreateIntensityAttr(0.5)
    return stage


@pytest.mark.parametrize("backend", ["native", "tubes"])
def test_sphere_and_dome_lights(backend):
    """Under a dome of radiance Ld the open plane receives π Ld; under a sphere
    light of radiance Ls, radius r at height d, the plane point below it
    receives π Ls (r/d)² (cos = 1 at its centre; the receiver sits off-axis,
    far below so the sphere's term is near that everywhere it looks)."""
    stage = _sphere_light_stage()
    scene = _scene(backend, stage)
    lights = bounce.read_lights(stage, Usd.TimeCode.Default())
    kinds = sorted(l["kind"] for l in lights)
    assert kinds == ["distant", "dome", "sphere"]
    # Irradiance straight at points of the plane.
    pos = np.array([[0.0, 0.0, 0.0], [40.0, 0.0, 0.0]]) - scene.origin
    nrm = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    e = bounce.irradiance(scene, lights, pos, nrm, scene.default_bias, np.arange(2, dtype=np.uint64), light_samples=4096,
                          origin=scene.origin)
    sphere_e = math.pi * 3.0 * (0.5 / 4.0) ** 2
    np.testing.assert_allclose(e[0], math.pi * 0.5 + sphere_e, rtol=0.03)
    # Far off the sphere light: its irradiance Ls Ω cos ≈ π Ls r² d / dist³.
    dist = math.hypot(40.0, 4.0)
    far = math.pi * 3.0 * 0.25 * 4.0 / dist ** 3
    np.testing.assert_allclose(e[1], math.pi * 0.5 + far, rtol=0.03)


def _sky_texture(path):
    """A small latlong Radiance map the bake reads (bright above, dark below)."""
    import dcc_scenes

    tex = np.zeros((4, 4, 3))
    tex[:2] = 1.0
    dcc_scenes.write_rgbe(path, tex)
    return path


def test_textured_dome_is_refused(tmp_path):
    stage = _plane_stage()
    dome = UsdLux.DomeLight.Define(stage, "/World/Sky")
    dome.CreateTextureFileAttr(Sdf.AssetPath(str(_sky_texture(tmp_path / "sky.hdr"))))
    with pytest.raises(bounce.Unsupported, match="textured DomeLight"):
        bounce.read_lights(stage, Usd.TimeCode.Default())
    # A texture that cannot be read leaves the dome untextured, as the bake
    # uses it: the truth models that.
    dome.GetTextureFileAttr().Set(Sdf.AssetPath("/nonexistent/sky.exr"))
    (light,) = [x for x in bounce.read_lights(stage, Usd.TimeCode.Default()) if x["kind"] == "dome"]
    assert light["texture"] is None


def _hair_stage():
    """A slab of B-spline strands over a lit grey floor, a sun 50° from the
    zenith (so the strands' sides are lit)."""
    th = math.radians(50)
    stage = _plane_stage(albedo=(0.5, 0.5, 0.5), half=5.0, light_dir=(math.sin(th), 0.0, -math.cos(th)), intensity=3.0)
    rng = np.random.default_rng(0)
    n = 200
    pts, counts = [], []
    for i in range(n):
        x, y = rng.uniform(-1, 1, 2)
        z0 = rng.uniform(0.05, 0.3)
        for k in range(6):
            pts.append((x + 0.05 * math.sin(k + i), y, z0 + 0.15 * k))
        counts.append(6)
    c = UsdGeom.BasisCurves.Define(stage, "/World/Hair")
    c.CreateTypeAttr("cubic")
    c.CreateBasisAttr("bspline")
    c.CreateWrapAttr("pinned")
    c.CreatePointsAttr(pts)
    c.CreateCurveVertexCountsAttr(counts)
    c.CreateWidthsAttr([0.02])
    c.SetWidthsInterpolation("constant")
    c.CreateDisplayColorAttr(Vt.Vec3fArray([Gf.Vec3f(0.6, 0.4, 0.2)] * n))
    UsdGeom.Primvar(c.GetDisplayColorAttr()).SetInterpolation("uniform")
    return stage


def test_native_and_tubes_agree_on_hair():
    """Receivers on the floor under the strands and on the strands: the
    bounce off the strands (round, Lambertian) and the floor, native against
    tubes, within their noise."""
    _native_or_skip()
    pytest.importorskip("embreex")
    stage = _hair_stage()
    lights = bounce.read_lights(stage, Usd.TimeCode.Default())
    nat = nc.NativeCurvesScene(stage)
    tub = gt.GroundTruthScene(stage)
    rng = np.random.default_rng(1)
    # Floor receivers looking up into the hair.
    pts = np.column_stack([rng.uniform(-0.8, 0.8, 60), rng.uniform(-0.8, 0.8, 60), np.full(60, 1e-3)])
    nrm = np.tile([0.0, 0.0, 1.0], (60, 1))
    a, sa = bounce.indirect(nat, lights, pts, nrm, 512, seed=2)
    b, sb = bounce.indirect(tub, lights, pts, nrm, 512, seed=2)
    assert a.mean() > 0.005  # the strands do bounce light onto the floor
    d = (a - b).mean(axis=1)
    noise = np.sqrt((sa ** 2 + sb ** 2).mean(axis=1))
    assert abs(d.mean()) < 3 * noise.mean() / math.sqrt(len(d)) + 0.03 * a.mean(), (d.mean(), noise.mean())
    # Receivers on strands (on the axis, own strand passed through), normal sideways.
    h = nat.hair["/World/Hair"][0]
    ci = np.arange(0, 200, 4)
    u = np.full(len(ci), 0.5)
    p = np.array([gt.evaluate_curve(h.ctype, h.basis, h.wrap, h.cvs_world[c], [0.5])[0][0] for c in ci])
    n_side = np.tile([1.0, 0.0, 0.0], (len(ci), 1))
    sid = np.arange(len(ci), dtype=np.uint64)
    a, sa = bounce.indirect(nat, lights, p, n_side, 512, seed=2, stream_ids=sid, exclude=nat.own_strand("/World/Hair", ci, u),
                            reference=nat.strand_tangent("/World/Hair", ci, u))
    b, sb = bounce.indirect(tub, lights, p, n_side, 512, seed=2, stream_ids=sid, exclude=tub.own_strand("/World/Hair", ci, u),
                            reference=tub.strand_tangent("/World/Hair", ci, u))
    d = (a - b).mean(axis=1)
    noise = np.sqrt((sa ** 2 + sb ** 2).mean(axis=1))
    assert a.mean() > 0.005
    assert abs(d.mean()) < 3 * noise.mean() / math.sqrt(len(d)) + 0.05 * a.mean(), (d.mean(), noise.mean(), a.mean())
    nat.close()


def test_strand_hit_normal_is_the_round_surface():
    """A ray hitting a straight round strand side-on: the normal is radial, the
    albedo the strand's displayColor."""
    _native_or_skip()
    stage = Usd.Stage.CreateInMemory()
    c = UsdGeom.BasisCurves.Define(stage, "/Hair")
    c.CreateTypeAttr("linear")
    c.CreatePointsAttr([(0, -5, 0), (0, 5, 0)])
    c.CreateCurveVertexCountsAttr([2])
    c.CreateWidthsAttr([0.2])
    c.CreateDisplayColorAttr([Gf.Vec3f(0.3, 0.6, 0.9)])
    for backend in ("native", "tubes"):
        scene = _scene(backend, stage)
        o = np.array([[1.0, 0.0, 0.05]]) - scene.origin
        d = np.array([[-1.0, 0.0, 0.0]], dtype=np.float32)
        hits = scene.first_hits(o.astype(np.float32), d)
        assert hits.hit[0] and hits.kind[0] == 1
        # Width 0.2: radius 0.1; the ray at height 0.05 meets the round surface at
        # sin = 0.05 / 0.1 = 0.5 above the axis' horizontal plane.
        expect = np.array([math.sqrt(1 - 0.5 ** 2), 0.0, 0.5])
        assert np.dot(hits.normal[0], expect) > (0.9999 if backend == "native" else 0.97), (backend, hits.normal[0])
        np.testing.assert_allclose(hits.albedo[0], [0.3, 0.6, 0.9], atol=1e-6)


# ------------------------------------------------------------------ hairgi verify: indirect and per-CV values

HAIR_PATH = "/World/Character/Hair"


@pytest.fixture(scope="module")
def lit_bake(tmp_path_factory):
    """The example groom, small (200 curves, 2 frames; a distant and a dome
    light), baked without the fade."""
    try:
        hv.resolve_truth("auto")
    except ImportError as exc:
        pytest.skip(f"no ground truth can run: {exc}")
    d = tmp_path_factory.mktemp("indirect_verify")
    groom = d / "groom200.usda"
    subprocess.run([sys.executable, str(ROOT / "examples" / "make_groom.py"), str(groom), "--curves", "200",
                    "--frames", "2"], check=True, capture_output=True)
    out, _, _ = bake_cli(groom, d, "--no-fade", name="groom_gi.usda")
    return groom, out


def _corrupt_primvar(out, name, fn, new_name):
    """A copy of the bake with every ``primvars:NAME`` (on Points, meshes and
    curves) replaced by fn(value)."""
    layer = Sdf.Layer.FindOrOpen(str(out))
    path = out.parent / new_name
    layer.Export(str(path))
    stage = Usd.Stage.Open(str(path))
    stage.SetEditTarget(stage.GetRootLayer())
    for prim in stage.Traverse():
        pv = UsdGeom.PrimvarsAPI(prim).GetPrimvar(name)
        if not pv or not pv.HasAuthoredValue():
            continue
        attr = pv.GetAttr()
        for t in attr.GetTimeSamples() or [Usd.TimeCode.Default()]:
            v = np.asarray(attr.Get(t), dtype=np.float32)
            value = fn(v).astype(np.float32)
            attr.Set(Vt.Vec3fArray.FromNumpy(value) if value.ndim == 2 else Vt.FloatArray.FromNumpy(value), t)
    stage.GetRootLayer().Save()
    return path


def _run(groom, out, **kw):
    return hv.verify(Usd.Stage.Open(str(groom)), Usd.Stage.Open(str(out)), samples=96, rays=128, seed=1, **kw)


def test_verify_reports_indirect_per_prim_and_frame(lit_bake):
    groom, out = lit_bake
    res = _run(groom, out)
    assert res["indirect"]["error"] is None and res["indirect"]["bake_bounces"] == 1
    assert sorted(x.split()[0] for x in res["indirect"]["lights"]) == ["distant", "dome"]
    for r in res["prims"]:
        assert [f["time"] for f in r["frames"]] == [1.0, 2.0]
        for f in r["frames"]:
            ind = f["indirect"]
            assert ind["n"] == f["n"] > 40
            for key in ("mae", "rms", "p95", "bias", "noise_rms", "ours_mean", "truth_mean", "rel_mae", "rel_bias"):
                assert math.isfinite(ind[key]), (r["prim"], key)
            assert ind["truth_mean"] > 0 and ind["rel_mae"] == pytest.approx(ind["mae"] / ind["truth_mean"])
            assert len(ind["truth_rgb"]) == 3
        assert [(t["from"], t["to"]) for t in r["temporal_indirect"]] == [(1.0, 2.0)]
    # The hair's bounce against the truth, within about twice what was measured
    # on this bake (2026-12-24: relative MAE 0.17, of which about half is the
    # truth's noise at 128 rays, relative bias -0.07; docs/verify.md).
    oh = res["overall"]["hair"]["indirect"]
    assert oh["rel_mae"] < 0.35 and abs(oh["rel_bias"]) < 0.15, oh
    table = hv.format_table(res)
    assert "indirect (mean of R, G, B)" in table and "overall hair indirect" in table
    json.dumps(hv.for_report(res), allow_nan=False)


def test_verify_catches_a_broken_indirect(lit_bake):
    groom, out = lit_bake
    good = _run(groom, out)
    zeros = _run(groom, _corrupt_primvar(out, "indirect", np.zeros_like, "ind_zeros.usda"))
    double = _run(groom, _corrupt_primvar(out, "indirect", lambda v: 2 * v, "ind_double.usda"))
    for kind in ("hair", "mesh"):
        g, z, d = (x["overall"][kind]["indirect"] for x in (good, zeros, double))
        # ours = 0: the error is minus the truth, point by point (same rays, same truth).
        assert z["truth_mean"] == pytest.approx(g["truth_mean"])
        assert z["rel_bias"] == pytest.approx(-1.0) and z["rel_mae"] == pytest.approx(1.0)
        assert d["ours_mean"] == pytest.approx(2 * g["ours_mean"], rel=1e-5)
        assert d["rel_mae"] > g["rel_mae"] + 0.5 and z["rel_mae"] > g["rel_mae"] + 0.5, (kind, g, d)


def test_verify_cvs_scores_every_curve_and_catches_broken_cv_values(lit_bake):
    groom, out = lit_bake
    res = _run(groom, out, cvs=120)
    cv = res["cvs"]
    assert cv["samples"] == 120 and [r["prim"] for r in cv["prims"]] == [HAIR_PATH]
    frames = cv["prims"][0]["frames"]
    assert [f["time"] for f in frames] == [1.0, 2.0]
    for f in frames:
        assert f["n"] == 120 and f["n_cvs"] == 200 * 24
        a = f["ao"]
        # Both curves with cloud points and the others are sampled.
        assert a["baked"]["n"] > 0 and a["unbaked"]["n"] > 0 and a["baked"]["n"] + a["unbaked"]["n"] == a["n"]
        assert 0 <= a["mae"] <= a["rms"] <= 1 and math.isfinite(a["bias"])
        assert f["indirect"]["n"] == 120 and f["indirect"]["truth_mean"] > 0
    t = cv["prims"][0]["temporal"]
    assert len(t) == 1 and t[0]["n"] == 120 and math.isfinite(t[0]["flicker_ratio"])
    o = cv["overall"]
    assert o["ao"]["n"] == 240 and "flicker_ratio" in o["ao"] and o["indirect"]["n"] == 240
    # The same CVs (identities chosen up front) when the per-CV values are broken.
    broken = _run(groom, _corrupt_primvar(out, "ao", lambda v: 1 - v, "cv_flip.usda"), cvs=120)
    b = broken["cvs"]["overall"]["ao"]
    assert b["mae"] > 2 * o["ao"]["mae"] + 0.1, (b, o["ao"])
    assert "per-CV ao (every curve)" in hv.format_table(res)


def test_verify_curve_points_read_the_cv_values_through_the_curves_basis(lit_bake):
    groom, out = lit_bake
    stage = Usd.Stage.Open(str(groom))
    curves = UsdGeom.BasisCurves(stage.GetPrimAtPath(HAIR_PATH))
    assert (curves.GetBasisAttr().Get(), curves.GetWrapAttr().Get()) == ("bspline", "nonperiodic")
    n = 24
    # Per-CV values rising linearly along each curve: a uniform B-spline
    # reproduces them, so a renderer reads (s + 1) / (n - 1) at segment
    # parameter s (the CVs' value at CV j is j / (n - 1), the curve passes
    # CV j's weight peak at s = j - 1).
    ramp = _corrupt_primvar(out, "ao", lambda v: np.tile(np.arange(n) / (n - 1), len(v) // n) if len(v) % n == 0 and len(v) > 1000
                            else v, "ramp.usda")
    extra = {}
    res = _run(groom, ramp, curve_points=120, per_point_extra=extra)
    got = [v for k, v in extra.items() if k[2] == "curve_points"]
    assert len(got) == 2
    for pick, ours, truth, se, baked, u in got:
        assert len(pick) == 120 and baked.any() and (~baked).any()
        np.testing.assert_allclose(ours, (u * (n - 3) + 1) / (n - 1), atol=1e-5)
    cp = res["curve_points"]
    assert cp["samples"] == 120 and cp["overall"]["ao"]["n"] == 240 and "flicker_ratio" in cp["overall"]["ao"]
    assert [f["time"] for f in cp["prims"][0]["frames"]] == [1.0, 2.0]
    # The bake itself, and the same samples with its values flipped.
    good = _run(groom, out, curve_points=120)["curve_points"]["overall"]["ao"]
    flipped = _run(groom, _corrupt_primvar(out, "ao", lambda v: 1 - v, "cp_flip.usda"), curve_points=120)
    assert flipped["curve_points"]["overall"]["ao"]["mae"] > 2 * good["mae"] + 0.1
    table = hv.format_table(res)
    assert "ao along the curves (as read)" in table and "overall curve points ao" in table
    assert "curve points ao MAE" in hv.summary_line(hv.for_report(res))


def test_bake_verify_cvs_lands_in_a_valid_report(lit_bake, tmp_path):
    jsonschema = pytest.importorskip("jsonschema")
    groom, _ = lit_bake
    _, rep, _ = bake_cli(groom, tmp_path, "--frames", "1", "--no-fade", "--verify", "24", "--verify-rays", "16",
                         "--verify-cvs", "24", "--verify-curve-points", "20", name="v.usda")
    v = rep["verify"]
    assert v["cvs"]["prims"][0]["frames"][0]["n"] == 24
    assert v["curve_points"]["prims"][0]["frames"][0]["n"] == 20
    assert v["prims"][0]["frames"][0]["indirect"]["n"] > 0
    schema = json.loads((ROOT / "schemas" / "report.schema.json").read_text())
    validator = jsonschema.Draft202012Validator(schema["$defs"]["verify"] | {"$defs": schema["$defs"]})
    errors = [e.message for e in validator.iter_errors(v)]
    assert not errors, errors[:3]


def test_what_the_indirect_truth_cannot_model_is_said_and_ao_still_scored(lit_bake, tmp_path):
    groom, out = lit_bake
    # A textured dome in the input: not modelled by the truth.
    inp = Usd.Stage.Open(str(groom))
    inp.SetEditTarget(inp.GetSessionLayer())
    sky = _sky_texture(tmp_path / "sky.hdr")
    UsdLux.DomeLight.Define(inp, "/World/TexturedSky").CreateTextureFileAttr(Sdf.AssetPath(str(sky)))
    res = hv.verify(inp, Usd.Stage.Open(str(out)), samples=16, rays=16, seed=1)
    assert "textured DomeLight" in res["indirect"]["error"]
    assert all(f["n"] > 0 and "indirect" not in f for r in res["prims"] for f in r["frames"])
    assert "overall" in res and "indirect" not in res["overall"]["hair"]
    assert "indirect not verified: " in hv.format_table(res)
    # A bake of two bounces (its hairgi:params say so): the truth traces one.
    layer = Sdf.Layer.FindOrOpen(str(out))
    two = out.parent / "two_bounces.usda"
    layer.Export(str(two))
    st = Usd.Stage.Open(str(two))
    for prim, _ in hv.hair_targets(st):
        params = json.loads(prim.GetCustomDataByKey("hairgi:params"))
        params["gi"]["bounces"] = 2
        prim.SetCustomDataByKey("hairgi:params", json.dumps(params))
    st.GetRootLayer().Save()
    res = _run(groom, two)
    assert res["indirect"]["bake_bounces"] == 2 and "2 bounces" in res["indirect"]["error"]
    assert all("indirect" not in f for r in res["prims"] for f in r["frames"])
    # --no-indirect: nothing traced for it.
    res = hv.verify(Usd.Stage.Open(str(groom)), Usd.Stage.Open(str(out)), samples=16, rays=16, indirect=False)
    assert res["indirect"]["enabled"] is False and res["truth"]["indirect_rays_traced"] == 0
    assert all("indirect" not in f for r in res["prims"] for f in r["frames"])
