"""``examples/cycles_bake_indirect.py``: Cycles (bpy from PyPI, ``make blender``) bakes the one-bounce
indirect at mesh vertices the way hairgi defines ``indirect``, on a scene with a closed form: a small
downward-facing card over a lit red floor. Cycles, hairgi's native truth and hairgi all give
``rho (E_sun + pi L_dome) / pi x F`` there (F: the cosine-weighted fraction of the card's hemisphere
the floor covers); the floor's direct sun is ``E / pi`` exactly (the light units)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time

import numpy as np
import pytest
from pxr import Gf, Usd, UsdGeom, UsdLux, Vt

from conftest import ROOT, bake_cli

sys.path.insert(0, str(ROOT / "tests" / "fixtures"))
import make_fixtures as mf  # noqa: E402  (the curve helper)

BLENDER_PY = ROOT / ".venv-blender" / "bin" / "python"
SCRIPT = ROOT / "examples" / "cycles_bake_indirect.py"

RHO = (0.8, 0.1, 0.1)  # the floor
HALF = 5.0  # the floor's half side
H = 1.0  # the card's height over the floor
SUN = 2.0  # DistantLight intensity (white)
THETA = math.radians(30.0)  # the sun's angle from the vertical
DOME = 0.5  # DomeLight intensity (white)


def _grid(stage, path, n, half, y, down=False):
    """An n x n vertex grid in the plane ``y``, normal +Y (or -Y with ``down``)."""
    mesh = UsdGeom.Mesh.Define(stage, path)
    xs = np.linspace(-half, half, n)
    mesh.CreatePointsAttr(Vt.Vec3fArray([Gf.Vec3f(float(x), float(y), float(z)) for z in xs for x in xs]))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray([4] * (n - 1) ** 2))
    quads = []
    for j in range(n - 1):
        for k in range(n - 1):
            q = [j * n + k, (j + 1) * n + k, (j + 1) * n + k + 1, j * n + k + 1]  # +Y by the right-hand rule
            quads += q[::-1] if down else q
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray(quads))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    return mesh


def write_scene(path):
    """The red floor, a grey card at height H facing down, a small B-spline tuft off to the side,
    a white sun 30 degrees from the vertical and a white dome. Y up, centimetres."""
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 0.01)
    stage.SetStartTimeCode(1)
    stage.SetEndTimeCode(1)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    floor = _grid(stage, "/World/Floor", 11, HALF, 0.0)
    floor.CreateDisplayColorAttr(Vt.Vec3fArray([Gf.Vec3f(*RHO)]))
    card = _grid(stage, "/World/Card", 3, 0.05, H, down=True)
    card.CreateDisplayColorAttr(Vt.Vec3fArray([Gf.Vec3f(0.5, 0.5, 0.5)]))  # grey: an albedo applied shows
    # A tuft far from the card (its bounce on the card is negligible): it exercises the curves.
    rng = np.random.default_rng(3)
    n_curves, n_cvs = 40, 6
    roots = rng.uniform(-0.3, 0.3, (n_curves, 2)) + np.array([3.5, 3.5])
    cvs = [(r[0] + 0.05 * s, 0.6 * s, r[1]) for r in roots for s in np.linspace(0, 1, n_cvs)]
    hair = mf.curves(stage, "/World/Tuft", [n_cvs] * n_curves, cvs, widths=[0.02], widths_interp=UsdGeom.Tokens.constant)
    hair.CreateDisplayColorAttr(Vt.Vec3fArray([Gf.Vec3f(0.7, 0.6, 0.5)]))
    sun = UsdLux.DistantLight.Define(stage, "/World/Sun")
    sun.CreateIntensityAttr(SUN)
    sun.CreateAngleAttr(0.5)
    # Shines along its -Z: tilt -Z from straight down (-Y) by THETA about Z.
    d = Gf.Vec3d(math.sin(THETA), -math.cos(THETA), 0.0)
    UsdGeom.Xformable(sun).AddTransformOp().Set(Gf.Matrix4d().SetRotate(Gf.Rotation(Gf.Vec3d(0, 0, 1), -d)))
    UsdLux.DomeLight.Define(stage, "/World/Dome").CreateIntensityAttr(DOME)
    stage.GetRootLayer().Save()
    return path


def _cover(a, h):
    """Cosine-weighted fraction of a hemisphere covered by a square of half side ``a`` centred at
    distance ``h`` below (four corner rectangles, the parallel-element form factor)."""
    x = a / h
    s = math.sqrt(1 + x * x)
    return 4 * (2 * x / s * math.atan(x / s)) / (2 * math.pi)


@pytest.fixture(scope="module")
def baked(tmp_path_factory):
    assert BLENDER_PY.exists(), f"{BLENDER_PY} missing: `make blender` (part of `make test`) installs bpy"
    d = tmp_path_factory.mktemp("cycles_bake")
    src = write_scene(d / "card.usda")
    out, _, _ = bake_cli(src, d, "--no-fade", name="card_gi.usdc")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    t0 = time.perf_counter()
    proc = subprocess.run([str(BLENDER_PY), str(SCRIPT), str(out), "--json", str(d / "c.json"), "--arrays",
                           str(d / "c.npz"), "--samples", "512", "--direct-samples", "16", "--truth-rays", "2048",
                           "--truth-light-samples", "16", "--threads", "2", "--hairgi-python", sys.executable],
                          capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    print(f"cycles_bake_indirect on the card: {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return json.loads((d / "c.json").read_text()), dict(np.load(d / "c.npz"))


def _row(summary, prim):
    return next(r for r in summary["meshes"] if r["prim"] == prim)


def test_the_card_gets_the_closed_form_bounce(baked):
    summary, arrays = baked
    expect = np.array(RHO) * (SUN * math.cos(THETA) + math.pi * DOME) / math.pi * _cover(HALF, H)
    cyc = arrays["|World|Card::cycles_indirect"]
    assert cyc.shape == (9, 3)
    # Cycles at the 9 vertices within 1 % of the closed form on average, each within 3 % (the noise
    # is the 3 % of rays that miss the floor: 0.8 % per vertex at 512 samples).
    assert np.allclose(cyc.mean(axis=0), expect, rtol=0.01), (cyc.mean(axis=0), expect)
    assert np.allclose(cyc, expect, rtol=0.03), (cyc, expect)
    # The native truth (same quantity, Embree) agrees as closely (2,048 rays: 0.4 % per vertex).
    truth = arrays.get("|World|Card::truth_indirect")
    if summary["truth"].get("error") is None:
        assert truth is not None
        assert np.allclose(truth.mean(axis=0), expect, rtol=0.01), (truth.mean(axis=0), expect)
        assert np.allclose(truth, expect, rtol=0.03), (truth, expect)
    # hairgi within 10 % (measured 6.8 % low on this card, the same with the sun or the dome alone).
    ours = arrays["|World|Card::hairgi_indirect"]
    assert np.allclose(ours.mean(axis=0), expect, rtol=0.10), (ours.mean(axis=0), expect)
    # The summary's numbers are those of the per-vertex values (mean of R, G, B, relative to Cycles).
    row = _row(summary, "/World/Card")
    st = row["hairgi_vs_cycles"]
    g_ours, g_cyc = ours.mean(axis=1), cyc.mean(axis=1)
    assert st["n"] == 9
    assert st["bias"] == pytest.approx((g_ours - g_cyc).mean(), rel=1e-3)
    assert st["mae"] == pytest.approx(np.abs(g_ours - g_cyc).mean(), rel=1e-3)
    assert st["rel_bias"] == pytest.approx((g_ours - g_cyc).mean() / g_cyc.mean(), rel=1e-3)
    assert row["cycles"]["mean"] == pytest.approx(g_cyc.mean(), rel=1e-3)


def test_the_light_units_match(baked):
    """The floor's direct sun at its unshadowed vertices is E cos / pi (Blender imports the USD
    light with normalize off and 4 x the intensity: the script sets it as hairgi reads it)."""
    summary, arrays = baked
    sun = arrays["|World|Floor::cycles_direct_sun"].mean(axis=1)
    expect = SUN * math.cos(THETA) / math.pi
    # The card's and the tuft's shadows fall on a few vertices; the rest are lit.
    lit = np.abs(sun / expect - 1) < 0.02
    assert lit.sum() >= 0.9 * len(sun), (lit.sum(), len(sun), np.median(sun))
    assert abs(np.median(sun) / expect - 1) < 0.005, (np.median(sun), expect)
    # And the dome: the floor sees almost all of it, E / pi = the dome's radiance.
    dome = arrays["|World|Floor::cycles_direct_dome"].mean(axis=1)
    assert abs(np.median(dome) / DOME - 1) < 0.03, np.median(dome)
    key = next(l for l in summary["lights"] if l.get("kind") == "distant")
    assert key["strength"] == pytest.approx(SUN) and key["direction_error_deg"] < 0.01, key


def test_the_curves_reach_cycles_as_the_usd_b_spline(baked):
    summary, _ = baked
    hair = next(h for h in summary["hair"] if h["prim"] == "/World/Tuft")
    # 40 curves of 6 CVs: 3 segments each, 4 points per segment plus the end.
    assert hair["basis"] == "bspline" and hair["curves"] == 40 and hair["skipped"] == 0
    assert hair["polyline_points"] == 40 * (3 * 4 + 1)
    assert hair["radius_min_max"] == pytest.approx([0.01, 0.01])
