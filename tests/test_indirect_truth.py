"""The ray-traced truth of ``indirect`` (hairgi.bounce): analytic cases on both
backends, and native against tubes on hair."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdShade, Vt

from hairgi import bounce
from hairgi import groundtruth as gt
from hairgi import native_curves as nc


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


def test_textured_dome_is_refused():
    stage = _plane_stage()
    dome = UsdLux.DomeLight.Define(stage, "/World/Sky")
    dome.CreateTextureFileAttr(Sdf.AssetPath("/nonexistent/sky.exr"))
    with pytest.raises(bounce.Unsupported, match="textured DomeLight"):
        bounce.read_lights(stage, Usd.TimeCode.Default())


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
        expect = np.array([math.sqrt(1 - 0.25 ** 2), 0.0, 0.25])
        assert np.dot(hits.normal[0], expect) > (0.9999 if backend == "native" else 0.97), (backend, hits.normal[0])
        np.testing.assert_allclose(hits.albedo[0], [0.3, 0.6, 0.9], atol=1e-6)
