"""The Blender round trip (issue 22, docs/blender.md): a small groom made in bpy
(Blender 5.0 from PyPI, ``make blender``), exported with Blender's own USD
exporter in metres and in centimetres, baked, checked against ``hairgi verify``
and imported back into Blender (tests/blender_groom.py does the Blender side)."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest
from pxr import Usd, UsdGeom

from conftest import ROOT, bake_cli, run_cli

BLENDER_PY = ROOT / ".venv-blender" / "bin" / "python"
SCRIPT = ROOT / "tests" / "blender_groom.py"
#: What a Blender export needs on the command line: its world dome has no rotation
#: in a Z-up stage and means +Z as the top pole.
BLENDER_ARGS = ("--dome-pole", "z")


def _blender(*args, cwd):
    if not BLENDER_PY.exists():
        pytest.fail(f"{BLENDER_PY} is missing: `make blender` installs it (make test does)")
    proc = subprocess.run([str(BLENDER_PY), str(SCRIPT), *map(str, args)], capture_output=True, text=True,
                          timeout=600, cwd=cwd)
    assert proc.returncode == 0, f"exit {proc.returncode}\nstdout:\n{proc.stdout[-3000:]}\nstderr:\n{proc.stderr[-3000:]}"
    return proc


@pytest.fixture(scope="module")
def exports(tmp_path_factory):
    """The groom exported by Blender in metres and in centimetres."""
    out = {}
    for units in ("m", "cm"):
        d = tmp_path_factory.mktemp(f"blender_{units}")
        _blender("export", d / "groom.usda", "--units", units, cwd=d)
        out[units] = d / "groom.usda"
    return out


@pytest.fixture(scope="module")
def bakes(exports):
    """Each export baked with --strict: nothing in Blender's export is skipped or
    guessed at (the .hdr world is read, every length follows the units)."""
    out = {}
    for units, src in exports.items():
        baked, rep, proc = bake_cli(src, src.parent, "--strict", *BLENDER_ARGS, "--threads", "2", name="groom_gi.usda")
        out[units] = (baked, rep)
    return out


def _prim(stage, type_name, name):
    found = [p for p in stage.Traverse() if p.GetTypeName() == type_name and p.GetName() == name
             and not str(p.GetPath()).startswith("/HairGI")]
    assert len(found) == 1, (type_name, name, found)
    return found[0]


def test_blender_export_is_read_as_blender_means_it(exports, bakes):
    """What Blender 5.0 writes: metres or centimetres, Z-up, a plain DomeLight with an
    .hdr texture and no rotation, 32-gon caps, catmullRom hair with widths. Baked with
    --strict (no warning) and --dome-pole z; without --dome-pole the dome is one warning."""
    stage = Usd.Stage.Open(str(exports["m"]))
    assert UsdGeom.GetStageUpAxis(stage) == "Z" and UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert UsdGeom.GetStageMetersPerUnit(Usd.Stage.Open(str(exports["cm"]))) == pytest.approx(0.01)
    dome = [p for p in stage.Traverse() if p.GetTypeName() == "DomeLight"]
    assert len(dome) == 1 and str(dome[0].GetAttribute("inputs:texture:file").Get().path).endswith(".hdr")
    torso = UsdGeom.Mesh(_prim(stage, "Mesh", "Cylinder"))
    assert max(torso.GetFaceVertexCountsAttr().Get()) == 32
    for units, (_, rep) in bakes.items():
        assert rep["n_warnings"] == 0 and rep["scene"]["up_axis"] == "Z", units
        lights = [s for s in rep["frame_reports"][0]["stages"] if s["stage"] == "direct"]
        assert lights, "the sun and the sky light the surfels"
        assert rep["scene"]["resolution"]["source"] == "default"  # Blender writes no RenderSettings
    _, rep, _ = bake_cli(exports["m"], exports["m"].parent, "--threads", "2", "--no-gi", name="nopole.usda")
    warned = [w for f in rep["frame_reports"] for w in f["warnings"]]
    assert len(warned) == 1 and "--dome-pole" in warned[0]["message"], warned


def test_metres_and_centimetres_exports_agree(bakes):
    """The same groom exported in metres and in centimetres bakes to the same AO at
    every CV and mesh vertex, within noise."""
    stages = {u: Usd.Stage.Open(str(b[0])) for u, b in bakes.items()}
    diffs = {}
    for type_name, name in (("BasisCurves", "Groom"), ("Mesh", "Sphere"), ("Mesh", "Cylinder"), ("Mesh", "Plane")):
        ao = {u: np.asarray(_prim(s, type_name, name).GetAttribute("primvars:ao").Get(Usd.TimeCode(1.0))) for u, s in stages.items()}
        assert len(ao["m"]) == len(ao["cm"]) > 0, name
        d = ao["m"] - ao["cm"]
        diffs[name] = (float(np.abs(d).max()), float(d.mean()))
    print("m - cm (max |d|, mean d):", diffs)
    assert diffs["Groom"][0] < 0.03 and abs(diffs["Groom"][1]) < 0.002, diffs
    for name in ("Sphere", "Cylinder", "Plane"):
        assert diffs[name][0] < 0.05 and abs(diffs[name][1]) < 0.005, diffs


def test_blender_bake_against_verify(exports, bakes):
    """hairgi verify (Embree) on the metre bake: hair and meshes within the README's bounds."""
    baked, _ = bakes["m"]
    vjson = baked.parent / "verify.json"
    run_cli("verify", exports["m"], baked, "--samples", "200", "--rays", "256", "--json", vjson, check=0)
    v = json.loads(vjson.read_text())
    print("verify overall:", json.dumps(v["overall"]))
    assert v["overall"]["hair"]["mae"] < 0.05 and abs(v["overall"]["hair"]["bias"]) < 0.03, v["overall"]
    assert v["overall"]["mesh"]["mae"] < 0.05, v["overall"]
    cyl = [p for p in v["prims"] if p["prim"].endswith("/Cylinder")]
    assert cyl and cyl[0]["frames"][0]["mae"] < 0.05, cyl


def test_results_import_back_into_blender(bakes):
    """Blender's USD importer reads the bake back: ``ao`` (and ``indirect``) arrive as
    point attributes on the curves, the meshes and the baked point cloud, equal to
    the layer's values."""
    baked, _ = bakes["m"]
    out = baked.parent / "imported.json"
    _blender("import", baked, out, cwd=baked.parent)
    objects = json.loads(out.read_text())["objects"]
    by_type = {}
    for o in objects:
        by_type.setdefault(o["type"], []).append(o)
    assert {"CURVES", "MESH", "POINTCLOUD"} <= set(by_type), [(o["object"], o["type"]) for o in objects]
    for kind in ("CURVES", "MESH", "POINTCLOUD"):
        for o in by_type[kind]:
            for name in ("ao", "indirect"):
                a = o["attributes"][name]
                assert a["present"] and a["in_layer"], (o["object"], name, a)
                assert a["domain"] == "POINT" and a.get("max_difference", 1.0) < 1e-5, (o["object"], name, a)
