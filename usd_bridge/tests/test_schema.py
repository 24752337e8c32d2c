"""hairgi's codeless API schemas: the plugin, its registration, and the bake
applying HairGIPointsAPI to every output Points prim and HairGIMeshAPI to every
receiving mesh's over."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

import hairgi  # registers the schema plugin, before any stage is opened
from hairgi import schema
from pxr import Plug, Sdf, Usd, UsdGeom

ROOT = Path(__file__).resolve().parents[2]
SOURCE = ROOT / "schemas" / "schema.usda"
RESOURCES = Path(schema.plugin_path())

POINTS_PROPERTIES = {
    "primvars:ao": "float[]",
    "primvars:indirect": "color3f[]",
    "primvars:hairgi:curveIndex": "int[]",
    "primvars:hairgi:u": "float[]",
    "primvars:hairgi:area": "float[]",
    "primvars:hairgi:tangent": "vector3f[]",
    "primvars:hairgi:fade": "float[]",
    "primvars:hairgi:environment": "color3f[]",
    "primvars:hairgi:bentNormal": "normal3f[]",
}
MESH_PROPERTIES = {"primvars:ao": "float[]", "primvars:indirect": "color3f[]", "primvars:hairgi:environment": "color3f[]"}
EXPECTED = {schema.POINTS_API: POINTS_PROPERTIES, schema.MESH_API: MESH_PROPERTIES}
# What each property's doc must say, beside the interpolation.
DOC_WORDS = {
    "primvars:ao": ("0 = open", "1 = fully occluded"),
    "primvars:indirect": ("linear RGB",),
    "primvars:hairgi:curveIndex": ("curveVertexCounts",),
    "primvars:hairgi:u": ("[0, 1]",),
    "primvars:hairgi:area": ("scene units squared",),
    "primvars:hairgi:tangent": ("world space", "Unit"),
    "primvars:hairgi:fade": ("[0, 1]",),
    "primvars:hairgi:bentNormal": ("world space",),
    "primvars:hairgi:environment": ("DomeLight", "not part of primvars:indirect"),
}


# ------------------------------------------------------------------ the plugin


def test_registry_knows_both_schemas_with_their_properties():
    registry = Usd.SchemaRegistry()
    assert schema.schemas_known()
    for name, props in EXPECTED.items():
        definition = registry.FindAppliedAPIPrimDefinition(name)
        assert definition is not None, name
        assert sorted(definition.GetPropertyNames()) == sorted(props), name
        for prop, type_name in props.items():
            spec = definition.GetAttributeDefinition(prop)
            assert str(spec.GetTypeName()) == type_name, (name, prop)
            assert spec.GetFallbackValue() is None, (name, prop)  # no value unless written
            assert definition.GetPropertyMetadata(prop, "interpolation") == "vertex", (name, prop)
        tf_type = Usd.SchemaRegistry.GetTypeFromSchemaTypeName(name)
        assert tf_type != Usd.SchemaRegistry.GetTypeFromSchemaTypeName("NoSuchSchemaAPI")
        assert Usd.SchemaRegistry.GetSchemaKind(tf_type) == Usd.SchemaKind.SingleApplyAPI
        assert Usd.SchemaRegistry.IsAppliedAPISchema(tf_type)
    assert list(Usd.SchemaRegistry.GetAPISchemaCanOnlyApplyToTypeNames(schema.POINTS_API)) == ["Points"]
    assert list(Usd.SchemaRegistry.GetAPISchemaCanOnlyApplyToTypeNames(schema.MESH_API)) == ["Mesh"]


def test_every_property_is_documented():
    registry = Usd.SchemaRegistry()
    for name, props in EXPECTED.items():
        definition = registry.FindAppliedAPIPrimDefinition(name)
        assert definition.GetDocumentation().strip(), name
        for prop in props:
            doc = definition.GetPropertyDefinition(prop).GetDocumentation()
            assert "vertex interpolation" in doc, (name, prop, doc)
            for word in DOC_WORDS[prop]:
                assert word in doc, (name, prop, word, doc)


def test_generated_files_match_the_source():
    """generatedSchema.usda and plugInfo.json are what usdGenSchema makes of
    schemas/schema.usda: same classes, properties, types, interpolation, docs."""
    source = Sdf.Layer.FindOrOpen(str(SOURCE))
    generated = Sdf.Layer.FindOrOpen(str(RESOURCES / "generatedSchema.usda"))
    assert "DO NOT EDIT" in generated.comment
    classes = [p for p in source.rootPrims if p.name != "GLOBAL"]
    assert sorted(p.name for p in classes) == sorted(EXPECTED)
    assert sorted(p.name for p in generated.rootPrims) == sorted(EXPECTED)
    text = (RESOURCES / "plugInfo.json").read_text()
    assert "@PLUG_INFO" not in text
    plug = json.loads("\n".join(line for line in text.splitlines() if not line.lstrip().startswith("#")))
    (plugin,) = plug["Plugins"]
    assert plugin["Name"] == schema.PLUGIN_NAME and plugin["Type"] == "resource"
    types = plugin["Info"]["Types"]
    for cls in classes:
        gen = generated.GetPrimAtPath(cls.path)
        assert gen.customData["userDocBrief"] == cls.customData["userDocBrief"]
        assert sorted(gen.properties.keys()) == sorted(cls.properties.keys()) == sorted(EXPECTED[cls.name])
        for prop in cls.properties:
            g = gen.properties[prop.name]
            assert g.typeName == prop.typeName, prop.path
            assert g.GetInfo("interpolation") == prop.GetInfo("interpolation") == "vertex", prop.path
            assert g.customData["userDocBrief"] == prop.customData["userDocBrief"], prop.path
            assert prop.documentation.strip(), prop.path
        info = types[cls.name]
        assert info["schemaKind"] == "singleApplyAPI" and info["schemaIdentifier"] == cls.name
        assert info["apiSchemaCanOnlyApplyTo"] == list(cls.customData["apiSchemaCanOnlyApplyTo"])


def test_register_is_idempotent():
    plugins_before = len(Plug.Registry().GetAllPlugins())
    schema.register()
    schema.register()
    hairgi.schema.register()
    assert len(Plug.Registry().GetAllPlugins()) == plugins_before
    plugin = Plug.Registry().GetPluginWithName(schema.PLUGIN_NAME)
    assert plugin is not None and plugin.isResource
    assert Path(plugin.resourcePath).resolve() == RESOURCES.resolve()
    assert schema.schemas_known()


def test_apply_adds_each_schema_once_and_refuses_invalid_prims():
    stage = Usd.Stage.CreateInMemory()
    pts = UsdGeom.Points.Define(stage, "/P").GetPrim()
    mesh = UsdGeom.Mesh.Define(stage, "/M").GetPrim()
    for _ in range(3):  # once per frame written
        schema.apply_points_api(pts)
        schema.apply_mesh_api(mesh)
    assert list(pts.GetAppliedSchemas()) == [schema.POINTS_API]
    assert list(mesh.GetAppliedSchemas()) == [schema.MESH_API]
    assert pts.HasAPI(schema.POINTS_API) and mesh.HasAPI(schema.MESH_API)
    listop = stage.GetRootLayer().GetPrimAtPath("/P").GetInfo("apiSchemas")
    assert list(listop.GetAddedOrExplicitItems()) == [schema.POINTS_API]
    # The schema's primvars are defined (no value) once applied.
    ao = UsdGeom.PrimvarsAPI(pts).GetPrimvar("ao")
    assert ao and not ao.HasAuthoredValue() and ao.GetInterpolation() == "vertex"
    with pytest.raises(ValueError):
        schema.apply_points_api(stage.GetPrimAtPath("/Nothing"))


# ------------------------------------------------------------------ real bakes


@pytest.fixture(scope="module")
def fixtures(tmp_path_factory):
    out = tmp_path_factory.mktemp("schema_fixtures")
    subprocess.run([sys.executable, str(ROOT / "tests" / "fixtures" / "make_fixtures.py"), str(out)], check=True,
                   capture_output=True)
    return out


def _bake(src, out):
    stage = Usd.Stage.Open(str(src))
    return hairgi.bake(stage, str(out), input_path=str(src))


@pytest.mark.parametrize("name", ["groom_small.usda", "all_bases.usda", "no_lights.usda", "meshes_only.usda"])
def test_bake_applies_the_schemas(fixtures, tmp_path, name):
    out = tmp_path / (Path(name).stem + "_gi.usda")
    result = _bake(fixtures / name, out)
    hair = {p["prim"] for f in result.report["frame_reports"] for p in f["hair_prims"]}
    stage = Usd.Stage.Open(str(out))
    layer = Sdf.Layer.FindOrOpen(str(out))
    points = [p for p in Usd.PrimRange(stage.GetPrimAtPath("/HairGI")) if p.IsA(UsdGeom.Points)] \
        if stage.GetPrimAtPath("/HairGI") else []
    assert len(points) == len(hair)
    for prim in points:
        assert schema.POINTS_API in prim.GetAppliedSchemas(), prim.GetPath()
        assert prim.HasAPI(schema.POINTS_API)
        # In the file itself, whatever registry reads it.
        listop = layer.GetPrimAtPath(prim.GetPath()).GetInfo("apiSchemas")
        assert schema.POINTS_API in listop.GetAddedOrExplicitItems(), prim.GetPath()
        # Applying the schema did not cost the primvars their authored interpolation.
        for pv in UsdGeom.PrimvarsAPI(prim).GetAuthoredPrimvars():
            assert pv.HasAuthoredInterpolation(), pv.GetAttr().GetPath()
    receivers = [spec.path for spec in _prim_specs(layer) if spec.specifier == Sdf.SpecifierOver
                 and "primvars:ao" in spec.properties]
    if name in ("groom_small.usda", "no_lights.usda", "meshes_only.usda"):
        assert receivers, "these scenes have meshes that receive AO"
    for path in receivers:
        prim = stage.GetPrimAtPath(path)
        if prim.IsA(UsdGeom.BasisCurves) and path in {Sdf.Path(h) for h in hair}:
            # The transfer stage's over of a hair prim: primvars only, no schema of ours.
            assert not layer.GetPrimAtPath(path).HasInfo("apiSchemas"), path
            continue
        assert prim.IsA(UsdGeom.Mesh), path
        assert schema.MESH_API in prim.GetAppliedSchemas(), path
        assert schema.MESH_API in layer.GetPrimAtPath(path).GetInfo("apiSchemas").GetAddedOrExplicitItems()
    # No prim carries a schema it was not meant to.
    for spec in _prim_specs(layer):
        applied = list(spec.GetInfo("apiSchemas").GetAddedOrExplicitItems()) if spec.HasInfo("apiSchemas") else []
        if schema.POINTS_API in applied:
            assert spec.typeName == "Points", spec.path
        if schema.MESH_API in applied:
            assert spec.path in receivers, spec.path


def test_no_empty_receiving_overs_without_gi(fixtures, tmp_path):
    """With GI off nothing is received: no mesh is marked HairGIMeshAPI."""
    out = tmp_path / "nogi.usda"
    hairgi.bake(Usd.Stage.Open(str(fixtures / "groom_small.usda")), str(out), params={"stages": {"gi": False}},
                input_path=str(fixtures / "groom_small.usda"))
    layer = Sdf.Layer.FindOrOpen(str(out))
    for spec in _prim_specs(layer):
        if spec.HasInfo("apiSchemas"):
            assert schema.MESH_API not in spec.GetInfo("apiSchemas").GetAddedOrExplicitItems(), spec.path


def _prim_specs(layer):
    specs = []
    layer.Traverse(Sdf.Path.absoluteRootPath, lambda p: specs.append(layer.GetPrimAtPath(p)) if p.IsPrimPath() else None)
    return specs


# ------------------------------------------------------------------ before or after a stage is opened

_PROCESS = textwrap.dedent("""
    import json, sys, warnings
    from pxr import Plug, Usd
    src, out, order = sys.argv[1:4]
    if order == "after":
        Usd.Stage.Open(src).GetPrimAtPath("/World")  # builds USD's schema registry
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        import hairgi
        from hairgi import schema
        stage = Usd.Stage.Open(src)
        hairgi.bake(stage, out, input_path=src)
    print(json.dumps({"known": schema.schemas_known(),
                      "plugin": Plug.Registry().GetPluginWithName("hairgi") is not None,
                      "warnings": [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]}))
""")


def test_register_before_or_after_a_stage_is_opened_writes_the_same_file(fixtures, tmp_path):
    src = str(fixtures / "groom_small.usda")
    results, files = {}, {}
    for order in ("before", "after"):
        out = tmp_path / order / "out.usda"
        out.parent.mkdir()
        proc = subprocess.run([sys.executable, "-c", _PROCESS, src, str(out), order], capture_output=True, text=True,
                              timeout=600)
        assert proc.returncode == 0, proc.stderr
        results[order] = json.loads(proc.stdout.strip().splitlines()[-1])
        files[order] = out.read_text().replace(str(tmp_path / order), "")
    assert results["before"] == {"known": True, "plugin": True, "warnings": []}
    # Registered too late for this process's schema registry: said so once, and
    # the file is the same.
    assert results["after"]["plugin"] and not results["after"]["known"]
    assert len(results["after"]["warnings"]) == 1 and "PXR_PLUGINPATH_NAME" in results["after"]["warnings"][0]
    assert files["after"] == files["before"]
    assert f'apiSchemas = ["{schema.POINTS_API}"]' in files["before"]
    # A process that registers in time sees the schema in the "after" file.
    stage = Usd.Stage.Open(str(tmp_path / "after" / "out.usda"))
    assert schema.POINTS_API in stage.GetPrimAtPath("/HairGI/World/Rig/Hair").GetAppliedSchemas()


def test_plugin_path_is_what_usd_tools_need(tmp_path, fixtures):
    """PXR_PLUGINPATH_NAME=plugin_path() makes a process that never imports
    hairgi (usdview, usdcat) know the schemas."""
    code = ("from pxr import Usd; import sys; "
            "d = Usd.SchemaRegistry().FindAppliedAPIPrimDefinition('HairGIPointsAPI'); "
            "sys.exit(0 if d is not None and 'primvars:ao' in d.GetPropertyNames() else 3)")
    env_with = {"PXR_PLUGINPATH_NAME": schema.plugin_path(), "PATH": "/usr/bin:/bin"}
    assert subprocess.run([sys.executable, "-c", code], env=env_with, capture_output=True).returncode == 0
    assert subprocess.run([sys.executable, "-c", code], env={"PATH": "/usr/bin:/bin"}, capture_output=True).returncode == 3
