"""Regression tests for what ``tests/fuzz_usd.py`` found: each scene is the
smallest form of a mutant that made ``hairgi bake``, ``stitch`` or ``verify``
print a traceback or write a non-finite output. Each fails without its fix.

The runs go through ``hairgi.cli.main`` (what the ``hairgi`` command runs) in
this process, so that an escaping exception fails the test with its traceback.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdShade, Vt

from hairgi import cli
from test_bad_input import _two_curve_prims


def _run(capsys, *args):
    code = cli.main([str(a) for a in args])
    err = capsys.readouterr().err
    return code, err


def _bake(capsys, src, out, *extra):
    report = Path(str(out) + ".json")
    code, err = _run(capsys, "bake", src, "--out", out, "--report", report, "--no-progress", "--curve-fraction", "1", *extra)
    return code, err, (json.loads(report.read_text()) if code == 0 else None)


def _warnings(rep, prim):
    found = [w for f in rep["frame_reports"] for w in f["warnings"] if w.get("prim") == prim]
    return found + [w for w in rep["plan"].get("warnings", []) if w.get("prim") == prim]


def _retype(prim, name, type_name, value):
    """``prim.name`` authored again with another value type (as a broken exporter writes it)."""
    layer = prim.GetStage().GetRootLayer()
    spec = layer.GetPrimAtPath(prim.GetPath())
    if name in spec.properties:
        spec.RemoveProperty(spec.properties[name])
    Sdf.AttributeSpec(spec, name, type_name).default = value  # Sdf: usd-core's Set() refuses the wrong type


# A hair prim whose attribute has the wrong type is skipped, naming the attribute and the type.
WRONG_TYPES = [
    ("points", Sdf.ValueTypeNames.Float2Array, Vt.Vec2fArray([(0, 0)] * 24), "float2[]"),
    ("curveVertexCounts", Sdf.ValueTypeNames.StringArray, Vt.StringArray(["a"] * 4), "string[]"),
    ("curveVertexCounts", Sdf.ValueTypeNames.Int64Array, Vt.Int64Array([2**40] * 4), "out of the range"),
    ("widths", Sdf.ValueTypeNames.TokenArray, Vt.TokenArray(["cubic"] * 24), "token[]"),
    ("widths", Sdf.ValueTypeNames.Matrix4d, Gf.Matrix4d(1), "matrix4d"),
]


@pytest.mark.parametrize("name,type_name,value,words", WRONG_TYPES, ids=[f"{w[0]}-{w[3]}" for w in WRONG_TYPES])
def test_attribute_of_the_wrong_type_skips_the_prim(capsys, tmp_path, name, type_name, value, words):
    src = tmp_path / "scene.usda"
    _two_curve_prims(src, lambda prim: _retype(prim, name, type_name, value))
    code, err, rep = _bake(capsys, src, tmp_path / "out.usda", "--no-gi")
    assert code == 0, err
    w = _warnings(rep, "/World/Bad")
    assert w and w[0]["attribute"] == name and words in w[0]["message"] and "prim skipped" in w[0]["message"], w
    stage = Usd.Stage.Open(str(tmp_path / "out.usda"))
    assert stage.GetPrimAtPath("/HairGI/World/Good").IsValid() and not stage.GetPrimAtPath("/HairGI/World/Bad").IsValid()


def test_hair_scaled_beyond_f32_areas_is_skipped(capsys, tmp_path):
    """A transform scaling the hair by 1e20: its areas overflowed f32 and the output
    held inf (primvars:hairgi:area). The prim is skipped, naming the transform."""
    def huge(prim):
        UsdGeom.Xformable(prim).AddTransformOp().Set(Gf.Matrix4d(1e20, 0, 0, 0, 0, 1e20, 0, 0, 0, 0, 1e20, 0, 1e8, 0, 0, 1))

    src = tmp_path / "scene.usda"
    _two_curve_prims(src, huge)
    out = tmp_path / "out.usda"
    code, err, rep = _bake(capsys, src, out, *GI)
    assert code == 0, err
    w = _warnings(rep, "/World/Bad")
    assert w and w[0]["attribute"] == "xformOpOrder" and "beyond 1e+15 scene units" in w[0]["message"], w
    _all_finite(out)


def test_transform_usd_refuses_skips_the_prim(capsys, tmp_path):
    """xformOpOrder naming an op that is not there: usd-core raises in ComputeLocalToWorldTransform."""
    src = tmp_path / "scene.usda"
    _two_curve_prims(src, lambda prim: prim.CreateAttribute("xformOpOrder", Sdf.ValueTypeNames.TokenArray,
                                                              variability=Sdf.VariabilityUniform).Set(["xformOp:missing"]))
    code, err, rep = _bake(capsys, src, tmp_path / "out.usda", "--no-gi")
    assert code == 0, err
    w = _warnings(rep, "/World/Bad")
    assert w and w[0]["attribute"] == "xformOpOrder" and "transform not computable" in w[0]["message"], w


def _scene_with_mesh_and_light(path, edit):
    """Two curve prims over a ground quad, lit by a distant light; ``edit(stage)`` breaks something."""
    _two_curve_prims(path, lambda prim: None)
    stage = Usd.Stage.Open(str(path))
    mesh = UsdGeom.Mesh.Define(stage, "/World/Ground")
    mesh.CreatePointsAttr([(-2, -0.1, -2), (6, -0.1, -2), (6, -0.1, 2), (-2, -0.1, 2)])
    mesh.CreateFaceVertexCountsAttr([4])
    mesh.CreateFaceVertexIndicesAttr([0, 3, 2, 1])
    UsdLux.DistantLight.Define(stage, "/World/Sun").CreateIntensityAttr(1.0)
    edit(stage)
    stage.GetRootLayer().Save()


def _all_finite(path):
    layer = Sdf.Layer.OpenAsAnonymous(str(path))
    found = []
    layer.Traverse(Sdf.Path.absoluteRootPath, found.append)
    for p in found:
        spec = layer.GetAttributeAtPath(p) if p.IsPropertyPath() else None
        for t in (layer.ListTimeSamplesForPath(p) if spec else []):
            try:
                a = np.asarray(layer.QueryTimeSample(p, t), dtype=np.float64)
            except (TypeError, ValueError):
                continue
            assert np.all(np.isfinite(a)), f"{p} at {t}"
        if spec is not None and spec.default is not None:
            try:
                a = np.asarray(spec.default, dtype=np.float64)
            except (TypeError, ValueError):
                continue
            assert np.all(np.isfinite(a)), p


GI = ["--microbuffer", "4", "--light-samples", "1", "--max-solid-angle", "0.5"]
BAD_LIGHTS = [
    ("inputs:intensity", lambda light: light.GetIntensityAttr().Set(float("inf")), "not a finite number"),
    ("inputs:intensity", lambda light: light.GetIntensityAttr().Set(1e30), "above"),
    ("inputs:exposure", lambda light: light.CreateExposureAttr(1e4), "above"),  # 2 ** 1e4 overflowed (OverflowError)
    ("inputs:intensity", lambda light: _retype(light.GetPrim(), "inputs:intensity", Sdf.ValueTypeNames.DoubleArray,
                                               Vt.DoubleArray([1.0, 2.0])), "expected a number"),
    ("inputs:color", lambda light: light.CreateColorAttr(Gf.Vec3f(float("nan"), 1, 1)), "finite"),
]


@pytest.mark.parametrize("attribute,edit,words", BAD_LIGHTS, ids=[f"{b[0]}-{k}" for k, b in enumerate(BAD_LIGHTS)])
def test_unusable_light_is_ignored_with_a_warning(capsys, tmp_path, attribute, edit, words):
    src = tmp_path / "scene.usda"
    _scene_with_mesh_and_light(src, lambda stage: edit(UsdLux.DistantLight(stage.GetPrimAtPath("/World/Sun"))))
    out = tmp_path / "out.usda"
    code, err, rep = _bake(capsys, src, out, *GI)
    assert code == 0, err
    w = _warnings(rep, "/World/Sun")
    assert w and w[0]["attribute"] == attribute and words in w[0]["message"] and "light ignored" in w[0]["message"], w
    _all_finite(out)


def test_albedo_beyond_one_gives_finite_bleeding(capsys, tmp_path):
    """A diffuseColor of 1e30 made the bounced light overflow to inf (primvars:indirect non-finite)."""
    def bright_material(stage):
        material = UsdShade.Material.Define(stage, "/World/Looks/Bright")
        shader = UsdShade.Shader.Define(stage, "/World/Looks/Bright/Surface")
        shader.CreateIdAttr("UsdPreviewSurface")
        shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(1e30, 1e30, 1e30))
        material.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
        UsdShade.MaterialBindingAPI.Apply(stage.GetPrimAtPath("/World/Ground")).Bind(material)

    src = tmp_path / "scene.usda"
    _scene_with_mesh_and_light(src, bright_material)
    out = tmp_path / "out.usda"
    code, err, rep = _bake(capsys, src, out, *GI)
    assert code == 0, err
    # (The ground also has USD's fallback subdivisionScheme, catmullClark: a warning of its own.)
    w = [x for x in _warnings(rep, "/World/Ground") if x.get("attribute") != "subdivisionScheme"]
    assert w and "outside [0, 1]" in w[0]["message"], w
    _all_finite(out)


RUN_LEVEL = [
    ("upAxis", lambda layer: layer.pseudoRoot.SetInfo("upAxis", "W"), "upAxis = 'W' is not Y or Z"),
    ("metersPerUnit", lambda layer: layer.pseudoRoot.SetInfo("metersPerUnit", 0.0), "metersPerUnit = 0.0"),
    # Copied into the output, which usd-core then could not open again.
    ("framesPerSecond", lambda layer: setattr(layer, "framesPerSecond", -24.0), "framesPerSecond = -24.0 is not a positive number"),
    # A million frames from the stage's own range: the run used to go on for hours.
    ("startTimeCode", lambda layer: setattr(layer, "startTimeCode", -1e6) or setattr(layer, "endTimeCode", 2.0),
     "1000003 frames, more than 10000"),
]


@pytest.mark.parametrize("key,edit,words", RUN_LEVEL, ids=[r[0] for r in RUN_LEVEL])
def test_unusable_layer_metadata_is_exit_2(capsys, tmp_path, key, edit, words):
    src = tmp_path / "scene.usda"
    _two_curve_prims(src, lambda prim: None)
    layer = Sdf.Layer.FindOrOpen(str(src))
    edit(layer)
    layer.Save()
    out = tmp_path / "out.usda"
    code, err, _ = _bake(capsys, src, out, "--no-gi")
    assert code == 2 and str(src) in err and words in err, err
    assert not out.exists()


def test_camera_usd_cannot_transform_is_exit_2(capsys, tmp_path):
    def bad_camera(stage):
        cam = UsdGeom.Camera.Define(stage, "/World/Cam")
        cam.GetPrim().CreateAttribute("xformOpOrder", Sdf.ValueTypeNames.TokenArray, variability=Sdf.VariabilityUniform).Set(["bogus"])

    src = tmp_path / "scene.usda"
    _two_curve_prims(src, lambda prim: None)
    stage = Usd.Stage.Open(str(src))
    bad_camera(stage)
    stage.GetRootLayer().Save()
    code, err, _ = _bake(capsys, src, tmp_path / "out.usda", "--no-gi")
    assert code == 2 and "camera /World/Cam.xformOpOrder" in err and "--camera" in err, err


def test_camera_of_zero_focal_length_is_exit_2(capsys, tmp_path):
    src = tmp_path / "scene.usda"
    _two_curve_prims(src, lambda prim: None)
    stage = Usd.Stage.Open(str(src))
    UsdGeom.Camera.Define(stage, "/World/Cam").CreateFocalLengthAttr(0.0)
    stage.GetRootLayer().Save()
    code, err, _ = _bake(capsys, src, tmp_path / "out.usda", "--no-gi")
    assert code == 2 and "camera /World/Cam" in err and "focalLength 0" in err, err


def test_render_settings_naming_no_camera_is_noted(capsys, tmp_path):
    """RenderSettings.camera targeting a missing prim: IsA() on the invalid prim raised."""
    src = tmp_path / "scene.usda"
    _two_curve_prims(src, lambda prim: None)
    stage = Usd.Stage.Open(str(src))
    from pxr import UsdRender

    rs = UsdRender.Settings.Define(stage, "/Render/Settings")
    rs.CreateCameraRel().SetTargets(["/No/Camera"])
    rs.CreateResolutionAttr(Gf.Vec2i(0, 1080))
    stage.GetRootLayer().Save()
    code, err, rep = _bake(capsys, src, tmp_path / "out.usda", "--no-gi")
    assert code == 0, err
    reasons = {r["reason"] for r in rep["left_out"] if r["prim"] == "/Render/Settings"}
    assert any("/No/Camera" in r for r in reasons) and any("resolution" in r for r in reasons), rep["left_out"]


def test_unreadable_file_whose_error_is_not_utf8(capsys, tmp_path):
    """usd-core's parse error quotes the file's bytes; str() of it raised UnicodeDecodeError."""
    src = tmp_path / "scene.usda"
    src.write_bytes(b'#usda 1.0\ndef Xform "W\xff\xfeorld" {\n')
    for args in (["bake", src, "--out", tmp_path / "o.usda"], ["verify", src, src], ["stitch", tmp_path / "s.usda", src]):
        code, err = _run(capsys, *args)
        assert code == 2 and "scene.usda" in err and "not a USD" in err, (args, err)


@pytest.fixture(scope="module")
def chunks(tmp_path_factory):
    """Two chunks of a two-frame bake (frames 1 and 2)."""
    base = tmp_path_factory.mktemp("chunks")
    src = base / "scene.usda"
    _two_curve_prims(src, lambda prim: prim.GetAttribute("points").Set(prim.GetAttribute("points").Get(), 2.0))
    layer = Sdf.Layer.FindOrOpen(str(src))
    layer.startTimeCode, layer.endTimeCode = 1, 2
    layer.Save()
    for f in (1, 2):
        code = cli.main(["bake", str(src), "--out", str(base / f"c{f}.usda"), "--frames", str(f), "--no-progress", "--no-gi"])
        assert code == 0
    return base


def _edited_chunk(chunks, tmp_path, edit):
    layer = Sdf.Layer.OpenAsAnonymous(str(chunks / "c2.usda"))
    edit(layer)
    bad = chunks / f"bad_{tmp_path.name}.usda"
    layer.Export(str(bad))
    return bad


STITCH = [
    ("a Points prim without points", lambda layer: setattr(layer.GetPrimAtPath("/HairGI/World"), "typeName", "Points"),
     "/HairGI/World is a Points prim without time-sampled points"),
    ("points as int", lambda layer: _retype_spec(layer, "/HairGI/World/Good.points", Sdf.ValueTypeNames.Int, {2.0: 3}),
     "points is int"),
    ("NaN width", lambda layer: layer.SetTimeSample("/HairGI/World/Good.widths", 2.0,
                                                    [float("nan")] + list(layer.QueryTimeSample("/HairGI/World/Good.widths", 2.0))[1:]),
     "not finite"),
    ("normals as token[]", lambda layer: _retype_spec(layer, "/HairGI/World/Good.points", Sdf.ValueTypeNames.TokenArray, {2.0: ["a"]}),
     "points is token[]"),
]


def _retype_spec(layer, path, type_name, samples):
    path = Sdf.Path(path)
    prim = layer.GetPrimAtPath(path.GetPrimPath())
    prim.RemoveProperty(layer.GetAttributeAtPath(path))
    spec = Sdf.AttributeSpec(prim, path.name, type_name)
    for t, v in samples.items():
        layer.SetTimeSample(spec.path, t, v)


@pytest.mark.parametrize("what,edit,words", STITCH, ids=[s[0] for s in STITCH])
def test_stitch_refuses_a_damaged_chunk(capsys, chunks, tmp_path, what, edit, words):
    bad = _edited_chunk(chunks, tmp_path, edit)
    out = tmp_path / "stitched.usda"
    code, err = _run(capsys, "stitch", out, chunks / "c1.usda", bad)
    assert code == 2 and str(bad) in err and words in err, err
    assert not out.exists()
    code, err = _run(capsys, "stitch", out, chunks / "c1.usda", chunks / "c2.usda")
    assert code == 0 and out.exists(), err



def test_verify_leaves_out_a_mesh_usd_cannot_transform(capsys, tmp_path):
    """The bake skips the mesh (warning on xformOpOrder); the ground truth raised on it."""
    src = tmp_path / "scene.usda"
    _scene_with_mesh_and_light(src, lambda stage: stage.GetPrimAtPath("/World/Ground").CreateAttribute(
        "xformOpOrder", Sdf.ValueTypeNames.TokenArray, variability=Sdf.VariabilityUniform).Set(["xformOp:missing"]))
    out = tmp_path / "out.usda"
    code, err, rep = _bake(capsys, src, out, *GI)
    assert code == 0, err
    assert any(w["attribute"] == "xformOpOrder" for w in _warnings(rep, "/World/Ground"))
    code, err = _run(capsys, "verify", src, out, "--samples", "3", "--rays", "8")
    assert code == 0, err


def test_a_material_usd_cannot_resolve_falls_back_to_display_color(capsys, tmp_path, monkeypatch):
    """A byte-damaged .usdc whose outputs:surface connection 'is not a path list-op':
    ComputeSurfaceSource raised (Tf.ErrorException, a RuntimeError) out of the reader."""
    def bright_material(stage):
        material = UsdShade.Material.Define(stage, "/World/Looks/M")
        shader = UsdShade.Shader.Define(stage, "/World/Looks/M/Surface")
        shader.CreateIdAttr("UsdPreviewSurface")
        shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(0.5, 0.5, 0.5))
        material.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
        UsdShade.MaterialBindingAPI.Apply(stage.GetPrimAtPath("/World/Ground")).Bind(material)

    src = tmp_path / "scene.usda"
    _scene_with_mesh_and_light(src, bright_material)

    def damaged(self, *args, **kwargs):
        raise RuntimeError(f"{src}</World/Looks/M.outputs:surface> field 'connectionPaths' is not a path list-op")

    monkeypatch.setattr(UsdShade.Material, "ComputeSurfaceSource", damaged)
    code, err, rep = _bake(capsys, src, tmp_path / "out.usda", *GI)
    assert code == 0, err
    # The mesh was read (with the default albedo), not skipped: it has its ao.
    layer = Sdf.Layer.OpenAsAnonymous(str(tmp_path / "out.usda"))
    assert layer.GetAttributeAtPath("/World/Ground.primvars:ao") is not None


@pytest.fixture(scope="module")
def fuzz_material(tmp_path_factory):
    import fuzz_usd

    return fuzz_usd.make_seeds(tmp_path_factory.mktemp("fuzz_seeds"))


# Mutants of seed 0 that broke the contract in the 5,000-mutant bench (docs/fuzz.md)
# and that no smaller scene reproduces (damaged .usdc bytes), rebuilt exactly (the
# fuzzer is deterministic) and run as the bench ran them. A stitch mutant starts
# from chunks the current hairgi bakes: if the output format changes, it becomes
# another mutant (and still has to pass).
BENCH_MUTANTS = {
    2596: "stitch: a chunk value usd-core cannot unpack raised Tf.ErrorException in the chunk checks",
    4863: "bake: a prim type name that is not UTF-8 raised UnicodeDecodeError in index_stage",
    3636: "verify: a baked layer with a primvar removed and a prim retyped raised RuntimeError from pxr",
    4910: "bake: a torso vertex at 3e38 made the GI run past the 60 s timeout (the mesh is now skipped, > 1e15)",
}
EXPECTED = {4910: "exit 0"}


@pytest.mark.parametrize("i", sorted(BENCH_MUTANTS), ids=[f"mutant{i}" for i in sorted(BENCH_MUTANTS)])
def test_bench_mutant(fuzz_material, tmp_path, i):
    import fuzz_usd

    if not (fuzz_usd.CONFORMANCE / "manifest.json").exists():
        # The bench's seed material includes the conformance files: without
        # them mutant i is another file (test_conformance skips the same way).
        pytest.skip(f"no conformance set at {fuzz_usd.CONFORMANCE} (set HAIRGI_SHARED)")

    desc = fuzz_usd.make_mutant(0, i, fuzz_material, tmp_path / f"m{i}")
    before = fuzz_usd._digest(desc["inputs"])
    code, escaped, stderr = fuzz_usd.run_in_process(desc)
    outcome, detail = fuzz_usd.classify(desc, code, escaped, stderr, 0.0, before)
    assert outcome == EXPECTED.get(i, "exit 2"), f"{BENCH_MUTANTS[i]}: {outcome}\n{detail}"
