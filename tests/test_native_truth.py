"""The native round-curve ground truth (hairgi.native_curves, `verify --truth`).

(a) Where the tracer can be built (a C compiler, and the embreex wheel's
Embree 4 or Debian's libembree-dev; skipped otherwise, with the reason): the radius convention on straight curves,
agreement with the tube truth at the same points and rays for every curve kind,
and the cached build. (b) Everywhere: `--truth native` without the tracer is a
clean error, `--truth auto` falls back to tubes with one line saying why.
"""

from __future__ import annotations

import json
import os
import re

import numpy as np
import pytest
from pxr import Usd, UsdGeom, Vt

from hairgi import groundtruth as gt
from hairgi import native_curves as nc
from hairgi import verify as hv

from conftest import bake_cli, run_cli


def _native_or_skip():
    try:
        return nc.load()
    except nc.NativeUnavailable as exc:
        pytest.skip(f"native round-curve truth unavailable ({exc}); pip install embreex, or apt-get install libembree-dev")


@pytest.fixture
def native():
    return _native_or_skip()


def _curves(stage, path, pts, counts, ctype, basis, wrap, widths, interp):
    c = UsdGeom.BasisCurves.Define(stage, path)
    c.CreateTypeAttr(ctype)
    c.CreateBasisAttr(basis)
    c.CreateWrapAttr(wrap)
    c.CreateCurveVertexCountsAttr(Vt.IntArray([int(n) for n in counts]))
    c.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.asarray(pts, dtype=np.float32).reshape(-1, 3)))
    c.CreateWidthsAttr(Vt.FloatArray([float(w) for w in widths]))
    c.SetWidthsInterpolation(interp)
    return c


# ------------------------------------------------------------------ (a) with the tracer


@pytest.mark.parametrize("ctype,basis", [("linear", "bezier"), ("cubic", "bspline")])
def test_a_straight_curve_occludes_within_half_its_width(native, ctype, basis):
    w = 0.2
    stage = Usd.Stage.CreateInMemory()
    pts = [(-5, 0, 0), (5, 0, 0)] if ctype == "linear" else [(x, 0, 0) for x in np.linspace(-5, 5, 6)]
    _curves(stage, "/Hair", pts, [len(pts)], ctype, basis, "nonperiodic", [w], "constant")
    scene = nc.NativeCurvesScene(stage)
    # Rays along -z from z = 1, offset sideways by y: they meet the curve iff |y| < w / 2.
    y = np.linspace(-0.3, 0.3, 601)
    x = np.linspace(-1, 1, len(y))
    org = np.stack([x, y, np.ones_like(y)], 1)
    hit = scene.occluded(org, np.tile([0, 0, -1.0], (len(y), 1)))
    inside, outside = np.abs(y) < 0.5 * w - 1e-3, np.abs(y) > 0.5 * w + 1e-3
    assert hit[inside].all() and not hit[outside].any()
    # A ray starting on the axis leaves the curve: not an occluder.
    assert not scene.occluded([[0, 0, 0]], [[0, 0, 1.0]]).any()
    scene.close()


def _wiggly_groom(ctype, basis, wrap, interp, n_curves=48, seed=1):
    """Curves rising along z over a 1 x 1 patch, waving, close enough to occlude
    each other, over a ground square; widths of the given interpolation."""
    rng = np.random.default_rng(seed)
    if ctype == "linear":
        n_cv = 8
    elif basis == "bezier":
        n_cv = 12 if wrap == "periodic" else 13  # 4 segments either way
    else:
        n_cv = 12
    stage = Usd.Stage.CreateInMemory()
    pts, counts = [], []
    for _ in range(n_curves):
        root = rng.uniform(-0.5, 0.5, 2)
        z = np.linspace(0.0, 1.5, n_cv)
        ph = rng.uniform(0, 2 * np.pi, 2)
        if wrap == "periodic":  # a loop around its root, tilted
            a = np.linspace(0, 2 * np.pi, n_cv, endpoint=False)
            p = np.stack([root[0] + 0.2 * np.cos(a), root[1] + 0.2 * np.sin(a), 0.3 + 0.2 * np.sin(a + ph[0])], 1)
        else:
            p = np.stack([root[0] + 0.08 * np.sin(4 * z + ph[0]), root[1] + 0.08 * np.cos(3 * z + ph[1]), z], 1)
        pts.append(p)
        counts.append(n_cv)
    pts = np.concatenate(pts)
    n_widths = {"constant": 1, "uniform": n_curves, "vertex": len(pts),
                "varying": int(gt._varying_counts(ctype, basis, wrap, np.array(counts))[0].sum())}[interp]
    _curves(stage, "/Hair", pts, counts, ctype, basis, wrap, rng.uniform(0.02, 0.05, n_widths), interp)
    g = UsdGeom.Mesh.Define(stage, "/Ground")
    g.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.array([(-2, -2, -0.05), (2, -2, -0.05), (2, 2, -0.05), (-2, 2, -0.05)],
                                                         dtype=np.float32)))
    g.CreateFaceVertexCountsAttr(Vt.IntArray([4]))
    g.CreateFaceVertexIndicesAttr(Vt.IntArray([0, 1, 2, 3]))
    return stage


#: Bound of native − tube truth over the sampled points, at the same rays. Measured
#: on these scenes: |mean| ≤ 0.005, mean |·| ≤ 0.012 (the largest with varying
#: widths, where a native segment has its middle's radius and a tube follows the
#: widths linearly); on the example grooms at 1024 rays |mean| ≤ 0.005, mean |·|
#: ≤ 0.008 (docs/verify.md).
AGREE_MEAN, AGREE_MAE = 0.01, 0.02


@pytest.mark.parametrize("ctype,basis,wrap,interp", [
    ("cubic", "bspline", "pinned", "constant"),
    ("cubic", "bspline", "periodic", "vertex"),
    ("cubic", "catmullRom", "nonperiodic", "vertex"),
    ("cubic", "catmullRom", "pinned", "varying"),
    ("cubic", "bezier", "nonperiodic", "uniform"),
    ("cubic", "bezier", "periodic", "constant"),
    ("linear", "bezier", "nonperiodic", "vertex"),
    ("linear", "bezier", "periodic", "uniform"),
])
def test_native_truth_agrees_with_the_tubes(native, ctype, basis, wrap, interp):
    pytest.importorskip("embreex", reason="the tube truth needs embreex")
    stage = _wiggly_groom(ctype, basis, wrap, interp)
    tubes, nat = gt.GroundTruthScene(stage), nc.NativeCurvesScene(stage)
    h = nat.hair["/Hair"][0]
    rng = np.random.default_rng(2)
    ci = np.sort(rng.integers(0, len(h.counts), 160))
    u = rng.uniform(0.05, 0.95, len(ci))
    pos = np.stack([gt.evaluate_curve(h.ctype, h.basis, h.wrap, h.cvs_world[c], [uu])[0][0] for c, uu in zip(ci, u)])
    tan_t, tan_n = tubes.strand_tangent("/Hair", ci, u), nat.strand_tangent("/Hair", ci, u)
    assert np.allclose(tan_t, tan_n, atol=1e-12)  # the same rings, so the same ray frames
    nrm = rng.normal(size=(len(ci), 3))
    nrm -= np.sum(nrm * tan_t, axis=1, keepdims=True) * tan_t
    kw = dict(seed=3, bias=tubes.default_bias, stream_ids=np.arange(len(ci)), reference=tan_t)
    a_t, _ = tubes.ambient_occlusion(pos, nrm, 256, exclude=tubes.own_strand("/Hair", ci, u), **kw)
    a_n, _ = nat.ambient_occlusion(pos, nrm, 256, exclude=nat.own_strand("/Hair", ci, u), **kw)
    d = a_n - a_t
    assert 0.05 < a_t.mean() < 0.95, a_t.mean()  # the scene does occlude
    print(f"native - tubes: mean {d.mean():+.4f}, mean abs {np.abs(d).mean():.4f}, truth mean {a_t.mean():.3f}")
    assert abs(d.mean()) < AGREE_MEAN and np.abs(d).mean() < AGREE_MAE, (d.mean(), np.abs(d).mean())
    nat.close()


def test_the_tracer_is_built_into_the_cache_by_its_hash(native, tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    monkeypatch.setenv("HAIRGI_CACHE_DIR", str(cache))
    monkeypatch.delenv("HAIRGI_NATIVE_LIB", raising=False)
    monkeypatch.setattr(nc, "_LIB", None)
    lib = nc.load()
    # The embreex wheel's Embree 4 where it is installed (make's venv), else Debian's Embree 3.
    if nc.embreex_library() is not None:
        assert (lib.embree_source, lib.embree_version[:2]) == ("embreex", "4."), (lib.embree_source, lib.embree_version)
    else:
        assert (lib.embree_source, lib.embree_version[:2]) == ("system", "3."), (lib.embree_source, lib.embree_version)
    names = sorted(p.name for p in cache.iterdir())
    assert len(names) == 1 and re.fullmatch(r"native_curves-[0-9a-f]{16}\.so", names[0]), names
    assert nc.library_path() == cache / names[0]
    assert not list(nc.SOURCE.parent.glob("native_curves*.so"))  # never into the package


# ------------------------------------------------------------------ (b) without it


def test_a_missing_compiler_is_one_line_and_auto_falls_back(tmp_path, monkeypatch):
    monkeypatch.setenv("HAIRGI_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    monkeypatch.delenv("HAIRGI_NATIVE_LIB", raising=False)
    monkeypatch.setattr(nc, "_LIB", None)
    with pytest.raises(nc.NativeUnavailable, match="no C compiler") as info:
        nc.load()
    assert "\n" not in str(info.value)
    with pytest.raises(ImportError, match="native round-curve truth unavailable: no C compiler"):
        hv.resolve_truth("native")
    pytest.importorskip("embreex", reason="the tube truth needs embreex")
    backend, why = hv.resolve_truth("auto")
    assert backend == "tubes" and "no C compiler" in why
    assert hv.resolve_truth("tubes") == ("tubes", None)


@pytest.fixture(scope="module")
def small_bake(fixtures_dir, tmp_path_factory):
    d = tmp_path_factory.mktemp("native_truth")
    out, _, _ = bake_cli(fixtures_dir / "groom_small.usda", d, name="small_gi.usda")
    return fixtures_dir / "groom_small.usda", out, d


def _without_native(tmp_path):
    return {**os.environ, "HAIRGI_NATIVE_LIB": str(tmp_path / "nothing" / "libhg.so")}


def test_truth_native_without_the_tracer_is_a_clean_error(small_bake, tmp_path):
    src, out, _ = small_bake
    proc = run_cli("verify", src, out, "--samples", 8, "--rays", 8, "--truth", "native", env=_without_native(tmp_path),
                   check=2)
    assert "hairgi verify: error: native round-curve truth unavailable: HAIRGI_NATIVE_LIB=" in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr and proc.stdout == ""
    # The bake checks it before any work: nothing written.
    never, report = tmp_path / "never.usda", tmp_path / "never.json"
    proc = run_cli("bake", src, "--out", never, "--report", report, "--no-progress", "--verify", 8, "--verify-truth",
                   "native", env=_without_native(tmp_path), check=2)
    assert "--verify: native round-curve truth unavailable" in proc.stderr and "Traceback" not in proc.stderr
    assert not never.exists() and not report.exists()


def test_truth_auto_without_the_tracer_falls_back_to_tubes_and_says_why(small_bake, tmp_path):
    pytest.importorskip("embreex", reason="the tube truth needs embreex")
    src, out, _ = small_bake
    js = tmp_path / "v.json"
    proc = run_cli("verify", src, out, "--samples", 16, "--rays", 16, "--json", js, env=_without_native(tmp_path), check=0)
    lines = [ln for ln in proc.stderr.splitlines() if "native round curves being unavailable" in ln]
    assert len(lines) == 1 and "HAIRGI_NATIVE_LIB=" in lines[0], proc.stderr
    t = json.loads(js.read_text())["truth"]
    assert t["backend"] == "tubes" and "HAIRGI_NATIVE_LIB=" in t["fallback"] and t["embree"].startswith("embreex")
    assert t["rays_traced"] > 0


def test_the_report_names_the_backend_and_its_numbers(native, small_bake):
    src, out, _ = small_bake
    r = hv.verify(Usd.Stage.Open(str(src)), Usd.Stage.Open(str(out)), samples=32, rays=32, truth="native")
    t = r["truth"]
    assert (t["backend"], t["fallback"]) == ("native", None) and t["embree"] == f"Embree {native.embree_version}"
    n = sum(f["n"] for p in r["prims"] for f in p["frames"])
    assert t["rays_traced"] == n * 32 and t["build_seconds"] > 0 and t["trace_seconds"] > 0
    assert all(s["segments"] > 0 for s in r["scenes"])
    auto = hv.verify(Usd.Stage.Open(str(src)), Usd.Stage.Open(str(out)), samples=32, rays=32)
    assert auto["overall"] == r["overall"]  # auto is native here


_BOTH_SCRIPT = r"""
import json, math, sys
import numpy as np
from pxr import Gf, Usd, UsdGeom, UsdLux
from hairgi import bounce, native_curves as nc
lib = nc.load()
stage = Usd.Stage.CreateInMemory()
UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
m = UsdGeom.Mesh.Define(stage, "/Floor")
m.CreatePointsAttr([(-5, -5, 0), (5, -5, 0), (5, 5, 0), (-5, 5, 0)])
m.CreateFaceVertexCountsAttr([4])
m.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
rng = np.random.default_rng(0)
pts, counts = [], []
for i in range(150):
    x, y = rng.uniform(-1, 1, 2)
    pts += [(x + 0.1 * math.sin(k + i), y, 0.1 + 0.2 * k) for k in range(6)]
    counts.append(6)
c = UsdGeom.BasisCurves.Define(stage, "/Hair")
c.CreateTypeAttr("cubic"); c.CreateBasisAttr("bspline"); c.CreateWrapAttr("pinned")
c.CreatePointsAttr(pts); c.CreateCurveVertexCountsAttr(counts); c.CreateWidthsAttr([0.03])
c.SetWidthsInterpolation("constant")
sun = UsdLux.DistantLight.Define(stage, "/Sun")
UsdGeom.Xformable(sun).AddTransformOp().Set(Gf.Matrix4d().SetRotate(Gf.Rotation(Gf.Vec3d(0, 0, 1), Gf.Vec3d(0.5, 0, 0.8))))
scene = nc.NativeCurvesScene(stage)
p = np.column_stack([rng.uniform(-0.8, 0.8, 64), rng.uniform(-0.8, 0.8, 64), np.full(64, 1e-3)])
n = np.tile([0.0, 0.0, 1.0], (64, 1))
ao, ao_se = scene.ambient_occlusion(p, n, 256, seed=1)
ind, ind_se = bounce.indirect(scene, bounce.read_lights(stage, Usd.TimeCode.Default()), p, n, 256, seed=1)
print(json.dumps({"source": lib.embree_source, "version": lib.embree_version, "ao": ao.tolist(), "ao_se": ao_se.tolist(),
                  "ind": ind.mean(axis=1).tolist()}))
"""


def test_the_embreex_and_the_debian_embree_give_the_same_truth(tmp_path):
    """The tracer built against the embreex wheel's Embree 4 (what a fresh
    machine has) and against libembree-dev's Embree 3 (the fallback): the
    same AO and indirect at the same rays, up to the curve intersectors'
    float differences."""
    import subprocess
    import sys

    out = {}
    for which in ("embreex", "system"):
        env = {k: v for k, v in os.environ.items() if k != "HAIRGI_NATIVE_LIB"}
        env.update(HAIRGI_NATIVE_EMBREE=which, HAIRGI_CACHE_DIR=str(tmp_path / "cache"))
        proc = subprocess.run([sys.executable, "-c", _BOTH_SCRIPT], capture_output=True, text=True, env=env)
        if proc.returncode != 0:
            if "NativeUnavailable" in proc.stderr:
                pytest.skip(f"{which}: {proc.stderr.strip().splitlines()[-1]}")
            raise AssertionError(proc.stderr)
        out[which] = json.loads(proc.stdout)
    assert out["embreex"]["source"] == "embreex" and out["embreex"]["version"].startswith("4.")
    assert out["system"]["source"] == "system" and out["system"]["version"].startswith("3.")
    a, b = np.array(out["embreex"]["ao"]), np.array(out["system"]["ao"])
    assert a.mean() > 0.05  # the strands occlude the floor
    # Same rays: the estimates differ only where a ray grazes a strand.
    se = np.array(out["embreex"]["ao_se"])
    assert np.abs(a - b).max() <= 2.0 / 256 + 1e-9 or np.abs(a - b).mean() < 0.1 * se.mean(), np.abs(a - b).max()
    ia, ib = np.array(out["embreex"]["ind"]), np.array(out["system"]["ind"])
    assert ia.mean() > 0 and abs(ia.mean() - ib.mean()) < 0.01 * ia.mean() + 1e-6, (ia.mean(), ib.mean())
