"""The Embree ground truth (hairgi.groundtruth) and `verify` against it.

(a) The reference AO on scenes with closed-form answers; (b) the tube builder
and the curve evaluation it rests on; (c) `verify` on a real bake of
groom_small.usda, including that a broken AO is caught.

Tolerances on Monte-Carlo estimates are 5 standard errors of the tested mean
(one in ~3.5 million to fail by chance; the rays are seeded, so a run is
reproducible anyway).
"""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys

import numpy as np
import pytest

embreex = pytest.importorskip("embreex", reason="hairgi.groundtruth needs embreex (pip install embreex==4.4.0.post1)")

from pxr import Sdf, Usd, UsdGeom, Vt  # noqa: E402

from hairgi import groundtruth as gt  # noqa: E402
from hairgi import verify as hv  # noqa: E402

from conftest import ROOT, bake_cli  # noqa: E402

N_SIGMA = 5.0


def _mesh(stage, path, points, counts, indices):
    m = UsdGeom.Mesh.Define(stage, path)
    m.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.asarray(points, dtype=np.float32).reshape(-1, 3)))
    m.CreateFaceVertexCountsAttr(Vt.IntArray([int(c) for c in counts]))
    m.CreateFaceVertexIndicesAttr(Vt.IntArray([int(i) for i in indices]))
    return m


def _disc(stage, path, radius, height, n=512):
    """A disc of ``radius`` in the plane z = height, facing -z (n-gon, area within 3e-5 of πa²)."""
    ang = 2 * np.pi * np.arange(n) / n
    pts = np.concatenate([[[0, 0, height]], np.stack([radius * np.cos(ang), radius * np.sin(ang), np.full(n, height)], 1)])
    idx = []
    for i in range(n):
        idx += [0, 1 + (i + 1) % n, 1 + i]
    return _mesh(stage, path, pts, [3] * n, idx)


def _square(stage, path, half, z):
    pts = [(-half, -half, z), (half, -half, z), (half, half, z), (-half, half, z)]
    return _mesh(stage, path, pts, [4], [0, 3, 2, 1])


def _mean_ao(scene, n_points=64, rays=1024, normal=(0, 0, 1.0), point=(0, 0, 0), **kw):
    p = np.tile(np.asarray(point, float), (n_points, 1))
    n = np.tile(np.asarray(normal, float), (n_points, 1))
    ao, se = scene.ambient_occlusion(p, n, rays, **kw)
    mean = float(ao.mean())
    sigma = math.sqrt(max(mean * (1 - mean), 1e-12) / (n_points * rays))
    return mean, sigma, ao, se


# ------------------------------------------------------------------ (a) closed form


@pytest.mark.parametrize("radius,height", [(1.0, 1.0), (2.0, 1.0), (1.0, 3.0)])
def test_disc_on_axis_is_a2_over_a2_plus_h2(radius, height):
    stage = Usd.Stage.CreateInMemory()
    _disc(stage, "/Disc", radius, height)
    scene = gt.GroundTruthScene(stage)
    mean, sigma, _, _ = _mean_ao(scene, seed=3, bias=0.0)
    expected = radius ** 2 / (radius ** 2 + height ** 2)
    assert abs(mean - expected) < N_SIGMA * sigma, (mean, expected, sigma)


def test_square_is_its_form_factor():
    # Point below the centre of a parallel square of half-side s at height h:
    # four corner rectangles, F = (2/π)[A/√(1+A²) atan(A/√(1+A²))·2/2 ...] with A = s/h.
    s, h = 1.5, 1.0
    a = s / h
    f_quarter = (1 / (2 * math.pi)) * 2 * (a / math.sqrt(1 + a * a)) * math.atan(a / math.sqrt(1 + a * a))
    expected = 4 * f_quarter
    stage = Usd.Stage.CreateInMemory()
    _square(stage, "/Square", s, h)
    scene = gt.GroundTruthScene(stage)
    mean, sigma, _, _ = _mean_ao(scene, seed=4, bias=0.0)
    assert abs(mean - expected) < N_SIGMA * sigma, (mean, expected, sigma)


def test_plane_edge_on_is_one_half():
    stage = Usd.Stage.CreateInMemory()
    _square(stage, "/Ground", 1e4, 0.0)
    scene = gt.GroundTruthScene(stage)
    # Normal along the plane, 1e-3 above it: the directions below the horizon are blocked.
    mean, sigma, _, _ = _mean_ao(scene, normal=(1, 0, 0), point=(0, 0, 1e-3), seed=5, bias=0.0)
    assert abs(mean - 0.5) < N_SIGMA * sigma + 1e-3 / 1e4, (mean, sigma)


def test_inside_a_closed_box_is_one_and_open_sky_is_zero():
    stage = Usd.Stage.CreateInMemory()
    pts = [(x, y, z) for z in (-1, 1) for y in (-1, 1) for x in (-1, 1)]
    faces = [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]]
    _mesh(stage, "/Box", pts, [4] * 6, sum(faces, []))
    scene = gt.GroundTruthScene(stage)
    rng = np.random.default_rng(0)
    n = rng.normal(size=(50, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    p = rng.uniform(-0.5, 0.5, size=(50, 3))
    ao, se = scene.ambient_occlusion(p, n, 256, seed=1, bias=0.0)
    assert np.all(ao == 1.0) and np.all(se == 0.0)
    # Outside the box, facing away from it: nothing in the hemisphere.
    ao, _ = scene.ambient_occlusion(np.tile([0, 0, 2.0], (10, 1)), np.tile([0, 0, 1.0], (10, 1)), 256, bias=0.0)
    assert np.all(ao == 0.0)


def test_max_distance_and_seeding():
    stage = Usd.Stage.CreateInMemory()
    _disc(stage, "/Disc", 1.0, 1.0)
    scene = gt.GroundTruthScene(stage)
    far, _, _, _ = _mean_ao(scene, n_points=8, rays=256, bias=0.0, max_distance=0.9)
    assert far == 0.0  # the disc is at least 1 away
    _, _, a1, _ = _mean_ao(scene, n_points=8, rays=256, seed=7, bias=0.0)
    _, _, a2, _ = _mean_ao(scene, n_points=8, rays=256, seed=7, bias=0.0)
    _, _, a3, _ = _mean_ao(scene, n_points=8, rays=256, seed=8, bias=0.0)
    assert np.array_equal(a1, a2) and not np.array_equal(a1, a3)
    # A point's rays do not depend on which other points are traced with it.
    ao_one, _ = scene.ambient_occlusion([[0, 0, 0]], [[0, 0, 1.0]], 256, seed=7, bias=0.0, stream_ids=[5])
    assert ao_one[0] == a1[5]


def test_cosine_directions_are_cosine_distributed():
    n = np.tile([0.3, -0.4, math.sqrt(1 - 0.25)], (1, 1))
    u1, u2 = gt.uniform_pairs([1], 200000, seed=2)
    d = gt.cosine_directions(n, u1, u2)[0].astype(np.float64)
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-5)
    cos = d @ n[0]
    assert cos.min() >= -1e-6
    # E[cos θ] = 2/3 and E[cos² θ] = 1/2 under p(ω) = cos θ / π.
    assert abs(cos.mean() - 2 / 3) < N_SIGMA * cos.std() / math.sqrt(len(cos))
    assert abs((cos ** 2).mean() - 0.5) < N_SIGMA * (cos ** 2).std() / math.sqrt(len(cos))


# ------------------------------------------------------------------ (b) tubes and curves


def _curves(stage, path, pts, counts, ctype, basis, wrap, widths, interp="vertex"):
    c = UsdGeom.BasisCurves.Define(stage, path)
    c.CreateTypeAttr(ctype)
    c.CreateBasisAttr(basis)
    c.CreateWrapAttr(wrap)
    c.CreateCurveVertexCountsAttr(Vt.IntArray(counts))
    c.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.asarray(pts, dtype=np.float32)))
    c.CreateWidthsAttr(Vt.FloatArray([float(w) for w in widths]))
    c.SetWidthsInterpolation(interp)
    return c


def test_straight_tube_is_hit_at_half_the_width():
    w = 0.2
    stage = Usd.Stage.CreateInMemory()
    _curves(stage, "/Hair", [(-5, 0, 0), (5, 0, 0)], [2], "linear", "bezier", "nonperiodic", [w], "constant")
    scene = gt.GroundTruthScene(stage)
    m = gt.DEFAULT_SIDES
    r_corner = 0.5 * w * math.pi / (m * math.sin(math.pi / m))
    # Rays from 1 unit away in every direction around the axis, aimed at it.
    ang = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    x = np.linspace(-4, 4, 720)
    radial = np.stack([np.zeros_like(ang), np.cos(ang), np.sin(ang)], 1)
    org = np.stack([x, np.zeros_like(x), np.zeros_like(x)], 1) + radial - scene.origin
    r = scene.scene.run(org.astype(np.float32), (-radial).astype(np.float32), query="INTERSECT", output=1)
    assert np.all(r["geomID"] >= 0)
    dist_from_axis = 1.0 - r["tfar"]
    # Between the flat of the m-gon and its corner; their mean is w/2 within 1%.
    assert dist_from_axis.min() >= r_corner * math.cos(math.pi / m) - 1e-5
    assert dist_from_axis.max() <= r_corner + 1e-5
    assert abs(dist_from_axis.mean() - w / 2) < 0.01 * w / 2 + 0.03 * w / 2
    assert np.all(np.abs(dist_from_axis - w / 2) < 0.06 * w / 2)


@pytest.mark.parametrize("basis", ["bspline", "catmullRom"])
def test_pinned_tube_passes_through_its_end_cvs(basis):
    pts = np.array([(0, 0, 0), (1, 2, 0), (3, 1, 1), (4, 3, 0), (6, 2, 2)], float)
    stage = Usd.Stage.CreateInMemory()
    _curves(stage, "/Hair", pts, [5], "cubic", basis, "pinned", [0.05], "constant")
    scene = gt.GroundTruthScene(stage)
    h, tube, _ = scene.hair["/Hair"]
    m = gt.DEFAULT_SIDES
    rings = tube.vertices.reshape(-1, m, 3)
    assert np.allclose(rings[0].mean(axis=0), pts[0], atol=1e-9)
    assert np.allclose(rings[-1].mean(axis=0), pts[-1], atol=1e-9)
    assert len(rings) == 4 * gt.DEFAULT_RINGS_PER_SEGMENT + 1  # pinned: n - 1 segments
    # A ray along the end tangent's normal through P0 meets the tube w/2 from P0.
    _, der = gt.evaluate_curve("cubic", basis, "pinned", pts, [0.0])
    t = der[0] / np.linalg.norm(der[0])
    side = np.cross(t, [0, 0, 1.0])
    side /= np.linalg.norm(side)
    org = (pts[0] + 0.02 * t + side - scene.origin)[None].astype(np.float32)
    r = scene.scene.run(org, (-side)[None].astype(np.float32), query="INTERSECT", output=1)
    assert r["geomID"][0] >= 0 and abs((1.0 - r["tfar"][0]) - 0.025) < 0.06 * 0.025 + 1e-4


def test_curve_evaluation_rules():
    p = np.array([(0, 0, 0), (1, 2, 0), (3, 1, 1), (4, 3, 0), (6, 2, 2), (7, 0, 0), (9, 1, 0)], float)
    # Bezier interpolates every third CV; segment k of n covers [k/n, (k+1)/n].
    pos, _ = gt.evaluate_curve("cubic", "bezier", "nonperiodic", p, [0, 0.5, 1])
    assert np.allclose(pos, p[[0, 3, 6]])
    # Catmull-Rom interpolates its interior CVs.
    pos, _ = gt.evaluate_curve("cubic", "catmullRom", "nonperiodic", p, np.arange(5) / 4)
    assert np.allclose(pos, p[1:6])
    # Periodic curves close: u = 0 and u = 1 meet, and the last segment uses CVs 0, 1.
    for basis in ("bspline", "catmullRom"):
        pos, _ = gt.evaluate_curve("cubic", basis, "periodic", p, [0, 1])
        assert np.allclose(pos[0], pos[1])
    # Uniform B-spline at a knot: (P0 + 4 P1 + P2) / 6.
    pos, _ = gt.evaluate_curve("cubic", "bspline", "nonperiodic", p, [0])
    assert np.allclose(pos[0], (p[0] + 4 * p[1] + p[2]) / 6)
    # Pinned B-spline: phantom 2 P0 - P1 makes it start at P0 with tangent along P1 - P0.
    pos, der = gt.evaluate_curve("cubic", "bspline", "pinned", p, [0, 1])
    assert np.allclose(pos, p[[0, -1]])
    assert np.allclose(np.cross(der[0], p[1] - p[0]), 0, atol=1e-9)
    # Linear periodic: n segments, the last returns to P0.
    pos, _ = gt.evaluate_curve("linear", "bezier", "periodic", p[:4], [0.875])
    assert np.allclose(pos[0], 0.5 * (p[3] + p[0]))
    # Derivative matches a finite difference.
    u = np.array([0.31])
    pa, da = gt.evaluate_curve("cubic", "catmullRom", "nonperiodic", p, u)
    pb, _ = gt.evaluate_curve("cubic", "catmullRom", "nonperiodic", p, u + 1e-6)
    assert np.allclose((pb - pa) / 1e-6, da, rtol=1e-4, atol=1e-4)
    assert gt.n_segments("cubic", "bezier", "nonperiodic", 8) == 0  # 4 + 3k only


def test_widths_interpolations_and_world_scale():
    pts = [(0, 0, 0), (1, 0, 0), (2, 0, 0), (3, 0, 0)]
    for widths, interp, expect in (
        ([0.1], None, [0.1, 0.1]),                             # one value: constant
        ([0.1, 0.3], "uniform", [0.1, 0.3]),                   # one per curve
        ([0.1, 0.2, 0.3, 0.4] * 2, "vertex", [0.1, 0.4]),      # linear: per CV at the ends
        ([0.2, 0.4, 0.2, 0.4], "varying", [0.2, 0.4]),         # segments + 1 per curve: 2
    ):
        stage = Usd.Stage.CreateInMemory()
        root = UsdGeom.Xform.Define(stage, "/Rig")
        root.AddScaleOp().Set((2.0, 2.0, 2.0))
        c = UsdGeom.BasisCurves.Define(stage, "/Rig/Hair")
        c.CreateTypeAttr("linear")
        c.CreateWrapAttr("nonperiodic")
        if interp == "varying":
            c.CreateCurveVertexCountsAttr(Vt.IntArray([2, 2]))
            c.CreatePointsAttr(Vt.Vec3fArray([(0, 0, 0), (1, 0, 0), (0, 1, 0), (1, 1, 0)]))
        else:
            c.CreateCurveVertexCountsAttr(Vt.IntArray([4, 4]))
            c.CreatePointsAttr(Vt.Vec3fArray(pts + [(x, 1, 0) for x, _, _ in pts]))
        c.CreateWidthsAttr(Vt.FloatArray(widths))
        if interp:
            c.SetWidthsInterpolation(interp)
        h = gt.read_hair(stage.GetPrimAtPath("/Rig/Hair"), Usd.TimeCode.Default())
        assert h.width_scale == pytest.approx(2.0)
        tube = gt.build_tubes(h)
        if interp == "uniform":
            got = [tube.ring_w[0][0], tube.ring_w[1][0]]
        else:
            got = [tube.ring_w[0][0], tube.ring_w[0][-1]]
        assert np.allclose(got, 2.0 * np.asarray(expect)), (interp, got)


def test_own_strand_is_not_its_own_occluder_but_other_strands_are():
    w = 0.1
    stage = Usd.Stage.CreateInMemory()
    # Two parallel strands 0.3 apart along x; receivers on strand 0 face +y (towards strand 1).
    _curves(stage, "/Hair", [(-5, 0, 0), (5, 0, 0), (-5, 0.3, 0), (5, 0.3, 0)], [2, 2], "linear", "bezier",
            "nonperiodic", [w], "constant")
    scene = gt.GroundTruthScene(stage)
    n_pts = 32
    p = np.stack([np.linspace(-2, 2, n_pts), np.zeros(n_pts), np.zeros(n_pts)], 1)
    u = (p[:, 0] + 5) / 10
    ex = scene.own_strand("/Hair", np.zeros(n_pts, int), u)
    # Facing away from strand 1: open, although every ray starts inside strand 0's tube.
    ao, _ = scene.ambient_occlusion(p, np.tile([0, -1.0, 0], (n_pts, 1)), 256, seed=1, bias=1e-4, exclude=ex)
    assert np.all(ao == 0.0)
    # That is the pass-through at work: a bare Embree ray from the axis meets the own tube at w/2.
    r = scene.scene.run((p - scene.origin).astype(np.float32), np.tile([0, -1.0, 0], (n_pts, 1)).astype(np.float32),
                        query="INTERSECT", output=1)
    assert np.all(r["geomID"] >= 0) and np.all(np.abs(r["tfar"] - w / 2) < 0.06 * w / 2)
    # Facing strand 1: an infinite cylinder of diameter w at distance d subtends
    # cosine-weighted occlusion (1/2)(sin β₂ − sin β₁) in the plane ⟂ its axis, β = ±asin(r/d):
    # occlusion = r / d = 0.05 / 0.3 for a long cylinder (here ±3 units, nearly infinite).
    ao, se = scene.ambient_occlusion(p, np.tile([0, 1.0, 0], (n_pts, 1)), 2048, seed=2, bias=1e-4, exclude=ex)
    expected = (w / 2) / 0.3
    sigma = math.sqrt(expected * (1 - expected) / (n_pts * 2048))
    # The finite length (≥ 3 units either side at 0.3: cos-weighted loss ≈ (0.3/3)² /2) is below 0.005.
    assert abs(ao.mean() - expected) < N_SIGMA * sigma + 0.005, (ao.mean(), expected)




def test_own_strand_counts_where_it_curls_back():
    w = 0.1
    stage = Usd.Stage.CreateInMemory()
    # A hairpin: out along +x at y = 0, back along -x at y = 0.3 (arc length >= 10 away).
    _curves(stage, "/Hair", [(-5, 0, 0), (5, 0, 0), (5, 0.3, 0), (-5, 0.3, 0)], [4], "linear", "bezier",
            "nonperiodic", [w], "constant")
    scene = gt.GroundTruthScene(stage)
    n_pts = 32
    p = np.stack([np.linspace(-2, 2, n_pts), np.zeros(n_pts), np.zeros(n_pts)], 1)
    u = (p[:, 0] + 5) / 10 / 3  # on the first of the 3 segments
    ex = scene.own_strand("/Hair", np.zeros(n_pts, int), u)
    ao, _ = scene.ambient_occlusion(p, np.tile([0, 1.0, 0], (n_pts, 1)), 2048, seed=3, bias=1e-4, exclude=ex)
    expected = (w / 2) / 0.3
    sigma = math.sqrt(expected * (1 - expected) / (n_pts * 2048))
    assert abs(ao.mean() - expected) < N_SIGMA * sigma + 0.005, (ao.mean(), expected)



# ------------------------------------------------------------------ (c) verify on a real bake

# Measured on groom_small.usda, default bake, 256 samples x 256 rays, seed 0
# (docs/verify.md): hair MAE 0.046 (noise floor 0.020 RMS), sphere MAE 0.021
# (noise 0.012). The bounds leave ~1.7x / 1.6x headroom for platform float
# differences; ao = 0 everywhere gives MAE = the truth's mean (0.140 hair,
# 0.039 sphere), uniform random ao ~0.4: both fail them.
HAIR_MAE_BOUND = 0.08
MESH_MAE_BOUND = 0.033
SAMPLES, RAYS = 256, 256


@pytest.fixture(scope="module")
def small_bake(fixtures_dir, tmp_path_factory):
    out_dir = tmp_path_factory.mktemp("verify_bake")
    src = out_dir / "groom_small.usda"
    shutil.copy(fixtures_dir / "groom_small.usda", src)
    out, _, _ = bake_cli(src, out_dir, name="groom_small_gi.usda")
    return src, out


def _verify(src, out, **kw):
    return hv.verify(Usd.Stage.Open(str(src)), Usd.Stage.Open(str(out)), samples=SAMPLES, rays=RAYS, seed=0, **kw)


def _corrupt(out, path, fn):
    """A copy of the bake beside it with every ao replaced by fn(ao, rng)."""
    layer = Sdf.Layer.FindOrOpen(str(out))
    copy_path = out.parent / path
    layer.Export(str(copy_path))
    stage = Usd.Stage.Open(str(copy_path))
    rng = np.random.default_rng(1)
    stage.SetEditTarget(stage.GetRootLayer())
    for prim in stage.Traverse():
        pv = UsdGeom.PrimvarsAPI(prim).GetPrimvar("ao")
        if not pv or not pv.HasAuthoredValue():
            continue
        attr = pv.GetAttr()
        times = attr.GetTimeSamples() or [Usd.TimeCode.Default()]
        for t in times:
            v = np.asarray(attr.Get(t), dtype=np.float32)
            attr.Set(Vt.FloatArray.FromNumpy(fn(v, rng).astype(np.float32)), t)
    stage.GetRootLayer().Save()
    return copy_path


def test_verify_on_groom_small_is_finite_and_within_the_bound(small_bake):
    src, out = small_bake
    res = _verify(src, out)
    assert res["format"] == "hairgi.verify/1"
    kinds = {r["prim"]: r["kind"] for r in res["prims"]}
    assert kinds == {"/HairGI/World/Rig/Hair": "hair", "/World/Rig/Sphere": "mesh"}
    for r in res["prims"]:
        assert len(r["frames"]) == 1
        for f in r["frames"]:
            assert f["n"] > 100
            for key in ("mae", "rms", "p95", "bias", "noise_rms", "ours_mean", "truth_mean"):
                assert math.isfinite(f[key]), (r["prim"], key)
            assert 0 <= f["mae"] <= f["rms"] <= 1 and f["p95"] <= 1
    assert res["overall"]["hair"]["mae"] < HAIR_MAE_BOUND, res["overall"]
    assert res["overall"]["mesh"]["mae"] < MESH_MAE_BOUND, res["overall"]
    json.dumps(res, allow_nan=False)
    table = hv.format_table(res)
    assert "/HairGI/World/Rig/Hair" in table and "overall hair" in table


def test_verify_catches_a_broken_ao(small_bake):
    src, out = small_bake
    good = _verify(src, out)
    zeros = _verify(src, _corrupt(out, "zeros.usda", lambda v, rng: np.zeros_like(v)))
    noise = _verify(src, _corrupt(out, "random.usda", lambda v, rng: rng.uniform(0, 1, v.shape)))
    for kind, bound in (("hair", HAIR_MAE_BOUND), ("mesh", MESH_MAE_BOUND)):
        g, z, n = good["overall"][kind], zeros["overall"][kind], noise["overall"][kind]
        assert z["mae"] > bound and n["mae"] > bound, (kind, z["mae"], n["mae"])
        assert n["mae"] > 0.25
        # With ao = 0 the error is exactly minus the truth, point by point.
        assert z["bias"] == pytest.approx(-z["mae"])
        assert z["mae"] > 1.5 * g["mae"]


def test_verify_temporal_stability_on_the_animated_groom(tmp_path):
    # The example groom, small (200 curves, 3 frames) to keep the bake short.
    groom = tmp_path / "groom200.usda"
    subprocess.run([sys.executable, str(ROOT / "examples" / "make_groom.py"), str(groom), "--curves", "200",
                    "--frames", "3"], check=True, capture_output=True)
    out, _, _ = bake_cli(groom, tmp_path, name="groom_gi.usda")
    res = hv.verify(Usd.Stage.Open(str(groom)), Usd.Stage.Open(str(out)), samples=96, rays=128, seed=2)
    assert res["frames"] == [1.0, 2.0, 3.0]
    hair = [r for r in res["prims"] if r["kind"] == "hair"]
    assert [r["prim"] for r in hair] == ["/HairGI/World/Character/Hair"]
    for r in res["prims"]:
        assert [f["time"] for f in r["frames"]] == [1.0, 2.0, 3.0]
        assert all(f["n"] > 40 and math.isfinite(f["mae"]) for f in r["frames"])
        assert [(t["from"], t["to"]) for t in r["temporal"]] == [(1.0, 2.0), (2.0, 3.0)]
        for t in r["temporal"]:
            # Sampled identities persist over frames (the filter may drop a few).
            assert t["n"] > 0.5 * r["frames"][0]["n"]
            assert math.isfinite(t["ours_mean_abs_delta"]) and t["truth_mean_abs_delta"] > 0
            assert math.isfinite(t["flicker_ratio"])
    assert res["overall"]["hair"]["mae"] < 0.2
    json.dumps(res, allow_nan=False)


def test_verify_cli_writes_json_and_exits_0(small_bake, tmp_path, capsys):
    src, out = small_bake
    js = tmp_path / "v.json"
    assert hv.main([str(src), str(out), "--samples", "32", "--rays", "32", "--json", str(js)]) == 0
    data = json.loads(js.read_text())
    assert data["samples"] == 32 and data["rays"] == 32 and data["input"] == str(src)
    assert "overall hair" in capsys.readouterr().out
    assert hv.main([str(src), str(tmp_path / "missing.usda")]) == 2


def test_rays_follow_the_geometry_when_a_reference_tangent_is_given():
    # Rotating normal and reference rotates every direction with them: the
    # same point gets the same rays relative to its strand on every frame.
    rng = np.random.default_rng(4)
    n = rng.normal(size=(20, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    ref = rng.normal(size=(20, 3))
    u1, u2 = gt.uniform_pairs(np.arange(20), 64, seed=9)
    d = gt.cosine_directions(n, u1, u2, ref).astype(np.float64)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    rot = q * np.sign(np.linalg.det(q))  # a proper rotation
    d_rot = gt.cosine_directions(n @ rot.T, u1, u2, ref @ rot.T).astype(np.float64)
    assert np.allclose(d @ rot.T, d_rot, atol=1e-5)
    assert np.all(np.einsum("nkj,nj->nk", d, n) >= -1e-6)
    edge = gt.vertex_edge(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 5, 5.0]]), np.array([[0, 1, 2]]))
    assert np.allclose(edge, [[1, 0, 0], [-1, 1, 0], [0, -1, 0], [0, 0, 0]])
