"""``examples/render_cycles.py``: Blender (bpy from PyPI, ``make blender``) reads the bake and
Cycles renders it: the hair is darker where the transferred ``ao`` is higher."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pxr import Gf, Usd, UsdGeom, UsdLux, Vt

from conftest import ROOT, bake_cli

BLENDER_PY = ROOT / ".venv-blender" / "bin" / "python"
SCRIPT = ROOT / "examples" / "render_cycles.py"


def _look_at(eye, target):
    return Gf.Matrix4d().SetLookAt(Gf.Vec3d(*eye), Gf.Vec3d(*target), Gf.Vec3d(0, 1, 0)).GetInverse()


def write_tiny_scene(path):
    """A dense tuft of 400 straight hairs on a ground plane under a dome, filling a close camera."""
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    stage.SetStartTimeCode(1)
    stage.SetEndTimeCode(1)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    n = 9
    xs = np.linspace(-3, 3, n)
    ground = UsdGeom.Mesh.Define(stage, "/World/Ground")
    ground.CreatePointsAttr(Vt.Vec3fArray([Gf.Vec3f(float(x), 0.0, float(z)) for z in xs for x in xs]))
    ground.CreateFaceVertexCountsAttr(Vt.IntArray([4] * (n - 1) ** 2))
    ground.CreateFaceVertexIndicesAttr(Vt.IntArray([i for j in range(n - 1) for k in range(n - 1)
                                                    for i in (j * n + k, (j + 1) * n + k, (j + 1) * n + k + 1, j * n + k + 1)]))
    ground.CreateDisplayColorAttr(Vt.Vec3fArray([Gf.Vec3f(0.6, 0.6, 0.6)]))
    rng = np.random.default_rng(5)
    n_curves, n_cvs = 400, 6
    roots = rng.uniform(-1, 1, (n_curves, 2)) * 0.8
    cv = [Gf.Vec3f(float(r[0] * (1 + 0.4 * s)), float(2.2 * s), float(r[1] * (1 + 0.4 * s)))
          for r in roots for s in np.linspace(0, 1, n_cvs)]
    hair = UsdGeom.BasisCurves.Define(stage, "/World/Hair")
    hair.CreateTypeAttr(UsdGeom.Tokens.linear)
    hair.CreateCurveVertexCountsAttr(Vt.IntArray([n_cvs] * n_curves))
    hair.CreatePointsAttr(Vt.Vec3fArray(cv))
    hair.CreateWidthsAttr(Vt.FloatArray([0.03]))
    hair.SetWidthsInterpolation(UsdGeom.Tokens.constant)
    hair.CreateDisplayColorAttr(Vt.Vec3fArray([Gf.Vec3f(0.7, 0.6, 0.5)]))
    # A dome only: Cycles lights the hair with it (direct only) and the bake's ao darkens it.
    UsdLux.DomeLight.Define(stage, "/World/Dome").CreateIntensityAttr(1.0)
    cam = UsdGeom.Camera.Define(stage, "/World/Camera")
    cam.CreateFocalLengthAttr(35.0)
    cam.CreateHorizontalApertureAttr(24.0)
    cam.CreateVerticalApertureAttr(24.0)
    cam.CreateClippingRangeAttr(Gf.Vec2f(0.1, 100.0))
    cam.AddTransformOp().Set(_look_at((0.0, 1.6, 4.2), (0.0, 1.0, 0.0)))
    stage.GetRootLayer().Save()
    return path


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    assert BLENDER_PY.exists(), f"{BLENDER_PY} missing: `make blender` (part of `make test`) installs bpy"
    d = tmp_path_factory.mktemp("cycles")
    src = write_tiny_scene(d / "tuft.usda")
    out, _, _ = bake_cli(src, d, name="tuft_gi.usdc")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}

    def render(name, *extra):
        t0 = time.perf_counter()
        proc = subprocess.run([str(BLENDER_PY), str(SCRIPT), str(out), "--out", str(d / f"{name}.png"), "--width", "64",
                               "--height", "64", "--samples", "16", "--threads", "2", "--passes", str(d / name), *extra],
                              capture_output=True, text=True, env=env, timeout=600)
        assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
        print(f"render_cycles {name} on the tuft, 64 x 64 px, 16 samples: {time.perf_counter() - t0:.1f} s", file=sys.stderr)
        summary = json.loads(proc.stdout[proc.stdout.index("\n{") + 1:])
        return summary, {k: np.load(d / name / f"{k}.npy") for k in ("without", "with", "ao", "hair")}

    # The shader as is (diffuse x (1 - ao) + albedo x indirect), and with the ao term alone.
    summary, arrays = render("full")
    _, ao_only = render("ao_only", "--no-indirect")
    return out, summary, arrays, ao_only, d / "full.png"


def test_blender_imports_the_primvars_of_curves_and_meshes(rendered):
    out, summary, _, _, side = rendered
    rows = {(r["prim"], r["primvar"]): r for r in summary["attributes"]}
    # Both primvars of the transfer stage, on the hair curves and on the mesh, equal to what USD reads.
    for key in [("/World/Hair", "ao"), ("/World/Hair", "indirect"), ("/World/Ground", "ao"), ("/World/Ground", "indirect")]:
        assert key in rows, (key, summary["attributes"])
        assert rows[key]["status"] in ("imported", "carried by this script from USD"), rows[key]
    assert rows[("/World/Hair", "ao")]["type"] == "CURVES"
    assert summary["width"] == 64 and summary["height"] == 64
    assert side.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # The layer does vary: a test of "darker where ao is higher" means something.
    stage = Usd.Stage.Open(str(out))
    ao = np.asarray(stage.GetPrimAtPath("/World/Hair").GetAttribute("primvars:ao").Get(1.0))
    assert ao.max() - ao.min() > 0.3, (ao.min(), ao.max())


def test_hair_pixels_are_darker_where_ao_is_higher(rendered):
    _, _, full, a, _ = rendered
    hair = a["hair"] > 0.5
    assert hair.sum() > 200, hair.sum()  # the tuft fills much of the 64 x 64 frame
    lum = lambda rgb: rgb @ np.array([0.2126, 0.7152, 0.0722])  # noqa: E731
    with_bake, without, ao = lum(a["with"])[hair], lum(a["without"])[hair], a["ao"][hair]
    assert ao.max() - ao.min() > 0.3
    # The picture with the ao term: the most occluded third of the hair pixels is darker than the most open third...
    lo, hi = np.quantile(ao, [1 / 3, 2 / 3])
    assert with_bake[ao >= hi].mean() < 0.6 * with_bake[ao <= lo].mean(), (with_bake[ao >= hi].mean(), with_bake[ao <= lo].mean())
    # ...and it is the bake's doing: per pixel, the render with it over the one without is about 1 - ao
    # (Cycles interpolates ao along the curve as the ao pass shows it; the same light and geometry otherwise).
    lit = without > 0.02
    assert lit.sum() > 100
    ratio = with_bake[lit] / without[lit]
    assert np.corrcoef(ratio, ao[lit])[0, 1] < -0.8, np.corrcoef(ratio, ao[lit])[0, 1]
    assert np.median(np.abs(ratio - (1.0 - ao[lit]))) < 0.1, np.median(np.abs(ratio - (1.0 - ao[lit])))
    # The full shader adds the bounced light on top of that: brighter than the ao term alone, darker than 1 - ao x 0.
    hair_full = full["hair"] > 0.5
    both = hair & hair_full
    gain = lum(full["with"])[both] - lum(a["with"])[both]
    assert gain.mean() > 0.01, gain.mean()
    assert np.allclose(full["without"], a["without"], atol=1e-5)  # the without-bake render does not depend on it
