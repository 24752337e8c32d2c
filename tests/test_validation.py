"""Every output of a set of real runs passes every validator of usd-core's
UsdValidation registry, and has what usdview needs: widths, extent,
displayColor, primvar sizes that fit their interpolation at every time sample,
Scope parents, a defaultPrim, and the input's upAxis and metersPerUnit."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

import hairgi  # registers the schemas (AttributeTypeMismatch then checks ours) before any stage opens
from pxr import Sdf, Usd, UsdGeom, UsdValidation

from conftest import ROOT, bake_cli

CLEAN = {"all_bases", "single_curve", "curves_only", "no_lights", "groom_small", "groom_small_offset",
         "groom_small_scaled", "meshes_only", "nonplanar_mesh", "empty_stage"}


@pytest.fixture(scope="module")
def outputs(groom, fixtures_dir, tmp_path_factory):
    """(input, output) of real runs: the example groom (600 curves, 3 frames) by
    the CLI, and every fixture that bakes cleanly by ``hairgi.bake`` (the same
    writer, without a Python start per run), each as .usda and .usdc."""
    out_dir = tmp_path_factory.mktemp("validation_runs")
    runs = []
    for ext in (".usda", ".usdc"):
        out, _, _ = bake_cli(groom, out_dir, name="groom_gi" + ext)
        runs.append((Path(groom), out))
    baked = set()
    for src in sorted(Path(fixtures_dir).glob("*.usda")):
        for ext in (".usda", ".usdc"):
            out = out_dir / (src.stem + "_gi" + ext)
            try:
                hairgi.bake(Usd.Stage.Open(str(src)), str(out), input_path=str(src))
            except hairgi.HairGIError:
                continue
            runs.append((src, out))
            baked.add(src.stem)
    assert CLEAN <= baked, f"fixtures that should bake cleanly did not: {sorted(CLEAN - baked)}"
    return runs


def _all_validators():
    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    assert len(validators) >= 20, [v.GetMetadata().name for v in validators]
    return validators


def _describe(error):
    sites = []
    for site in error.GetSites():
        if site.IsPrim() or site.IsProperty():
            sites.append(str(site.GetPrim().GetPath()) if site.IsPrim() else str(site.GetProperty().GetPath()))
    return f"{error.GetIdentifier()} [{', '.join(sites)}]: {error.GetMessage()}"


def _validate(ctx, stage):
    errors = list(ctx.Validate(stage)) + list(ctx.Validate(stage.GetRootLayer()))
    return [e for e in errors if not e.HasNoError()]


def test_every_validator_passes_on_every_output(outputs):
    ctx = UsdValidation.ValidationContext(_all_validators())
    failures, seen_warnings = [], []
    for src, out in outputs:
        stage = Usd.Stage.Open(str(out))
        for error in _validate(ctx, stage):
            if error.GetType() == UsdValidation.ValidationErrorType.Error:
                failures.append(f"{out.name}: {_describe(error)}")
            else:
                seen_warnings.append(f"{out.name}: {error.GetType().displayName}: {_describe(error)}")
    for text in seen_warnings:
        warnings.warn(f"UsdValidation: {text}")
    assert failures == []


def test_the_validators_can_fail(outputs):
    """The same validators flag an output stripped of what we always author."""
    ctx = UsdValidation.ValidationContext(_all_validators())
    _, out = outputs[0]
    layer = Sdf.Layer.CreateAnonymous(".usda")
    layer.TransferContent(Sdf.Layer.FindOrOpen(str(out)))
    del layer.subLayerPaths[:]
    for key in ("upAxis", "metersPerUnit", "defaultPrim"):
        layer.pseudoRoot.ClearInfo(key)
    names = {e.GetName() for e in _validate(ctx, Usd.Stage.Open(layer))}
    assert {"MissingUpAxisMetadata", "MissingMetersPerUnitMetadata", "MissingDefaultPrim"} <= names, names


_PLAIN_PROCESS = """
import json, sys
from pxr import Usd, UsdValidation
ctx = UsdValidation.ValidationContext(UsdValidation.ValidationRegistry().GetOrLoadAllValidators())
found = {}
for path in sys.argv[1:]:
    stage = Usd.Stage.Open(path)
    errs = list(ctx.Validate(stage)) + list(ctx.Validate(stage.GetRootLayer()))
    found[path] = [f"{e.GetType().displayName}: {e.GetIdentifier()}: {e.GetMessage()}" for e in errs if not e.HasNoError()]
print(json.dumps(found))
"""


def test_validators_pass_without_the_hairgi_plugin(outputs):
    """What a TD's own checker sees, in a process that never imports hairgi."""
    paths = [str(out) for _, out in outputs]
    proc = subprocess.run([sys.executable, "-c", _PLAIN_PROCESS, *paths], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    found = json.loads(proc.stdout.strip().splitlines()[-1])
    errors = {p: [e for e in errs if e.startswith("Error")] for p, errs in found.items()}
    assert {p: e for p, e in errors.items() if e} == {}
    for p, errs in found.items():
        for e in errs:
            warnings.warn(f"UsdValidation (no plugin) {Path(p).name}: {e}")


# ------------------------------------------------------------------ what usdview needs


def _expected_size(interp, n_points):
    return {"constant": 1, "uniform": 1, "vertex": n_points, "varying": n_points}[interp]


def _times(attr):
    samples = attr.GetTimeSamples()
    return [Usd.TimeCode(t) for t in samples] if samples else [Usd.TimeCode.Default()]


def test_points_prims_have_what_usdview_needs(outputs):
    checked = 0
    for src, out in outputs:
        stage = Usd.Stage.Open(str(out))
        layer = Sdf.Layer.FindOrOpen(str(out))
        root = stage.GetPrimAtPath("/HairGI")
        assert root and root.IsA(UsdGeom.Scope), out.name
        for prim in Usd.PrimRange(root):
            if not prim.IsA(UsdGeom.Points):
                # The contract: parents of the Points prims are Scopes (imageable, typed).
                assert prim.IsA(UsdGeom.Scope), f"{out.name}: {prim.GetPath()} is {prim.GetTypeName() or 'typeless'}"
                continue
            checked += 1
            where = f"{out.name}: {prim.GetPath()}"
            pts = UsdGeom.Points(prim)
            times = _times(pts.GetPointsAttr())
            assert pts.GetWidthsAttr().HasAuthoredValue(), where
            assert pts.GetExtentAttr().HasAuthoredValue(), where
            api = UsdGeom.PrimvarsAPI(prim)
            assert api.GetPrimvar("displayColor").HasAuthoredValue(), where
            authored = [pv for pv in api.GetAuthoredPrimvars() if pv.HasAuthoredValue()]
            spec = layer.GetPrimAtPath(prim.GetPath())
            for pv in authored:
                # Interpolation in the file: a reader without our schema falls back to constant.
                prop = spec.properties[pv.GetAttr().GetName()]
                assert prop.HasInfo("interpolation"), f"{where}.{pv.GetName()}: interpolation not authored"
                # Sampled at exactly the frames the points are, so no frame shows another's values.
                assert _times(pv.GetAttr()) == times, f"{where}.{pv.GetName()}"
            for attr in (pts.GetWidthsAttr(), pts.GetExtentAttr(), pts.GetNormalsAttr()):
                if attr.HasAuthoredValue():
                    assert _times(attr) == times, f"{where}.{attr.GetName()}"
            for t in times:
                p = np.asarray(pts.GetPointsAttr().Get(t), dtype=np.float64).reshape(-1, 3)
                n = len(p)
                assert np.all(np.isfinite(p)), where
                w = np.asarray(pts.GetWidthsAttr().Get(t))
                assert len(w) == _expected_size(pts.GetWidthsInterpolation(), n), f"{where} widths at {t}"
                assert np.all(w > 0), f"{where} widths at {t}"
                if pts.GetNormalsAttr().HasAuthoredValue():
                    normals = np.asarray(pts.GetNormalsAttr().Get(t))
                    assert len(normals) == _expected_size(pts.GetNormalsInterpolation(), n), f"{where} normals at {t}"
                for pv in authored:
                    value = pv.Get(t)
                    assert value is not None, f"{where}.{pv.GetName()} at {t}"
                    assert len(value) == _expected_size(pv.GetInterpolation(), n) * pv.GetElementSize(), \
                        f"{where}.{pv.GetName()} at {t}: {len(value)} values, {pv.GetInterpolation()}, {n} points"
                extent = np.asarray(pts.GetExtentAttr().Get(t), dtype=np.float64)
                if n:
                    half = float(np.max(w)) / 2
                    assert extent.shape == (2, 3), where
                    assert np.all(extent[0] <= p.min(axis=0) - half + 1e-4 * (1 + np.abs(p.min(axis=0)))), where
                    assert np.all(extent[1] >= p.max(axis=0) + half - 1e-4 * (1 + np.abs(p.max(axis=0)))), where
                    # usdview frames the prim with UsdGeom's bound: it must be ours.
                    cache = UsdGeom.BBoxCache(t, [UsdGeom.Tokens.default_])
                    box = cache.ComputeUntransformedBound(prim).GetRange()
                    assert np.allclose(box.GetMin(), extent[0]) and np.allclose(box.GetMax(), extent[1]), where
    assert checked >= 10


def test_receiving_meshes_have_one_value_per_vertex(outputs):
    checked = 0
    for src, out in outputs:
        stage = Usd.Stage.Open(str(out))
        layer = Sdf.Layer.FindOrOpen(str(out))
        specs = []
        layer.Traverse(Sdf.Path.absoluteRootPath, lambda p: specs.append(p) if p.IsPropertyPath() else None)
        for path in specs:
            if path.name not in ("primvars:ao", "primvars:indirect") or str(path).startswith("/HairGI"):
                continue
            prim = stage.GetPrimAtPath(path.GetPrimPath())
            # Receiving meshes, and the hair prims themselves (the transfer stage: one value per CV).
            assert prim.IsA(UsdGeom.Mesh) or prim.IsA(UsdGeom.BasisCurves), f"{out.name}: {path} is on a {prim.GetTypeName()}"
            pv = UsdGeom.PrimvarsAPI(prim).GetPrimvar(path.name.split(":", 1)[1])
            assert layer.GetPropertyAtPath(path).GetInfo("interpolation") == "vertex", f"{out.name}: {path}"
            mesh_points = UsdGeom.PointBased(prim).GetPointsAttr()
            for t in _times(pv.GetAttr()):
                value = pv.Get(t)
                assert len(value) == len(mesh_points.Get(t)), f"{out.name}: {path} at {t}"
                checked += 1
    assert checked > 0


def test_stage_metadata_is_the_inputs(outputs):
    for src, out in outputs:
        stage = Usd.Stage.Open(str(out))
        scene = Usd.Stage.Open(str(src))
        layer = stage.GetRootLayer()
        where = out.name
        assert layer.pseudoRoot.HasInfo("upAxis") and layer.pseudoRoot.HasInfo("metersPerUnit"), where
        assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.GetStageUpAxis(scene), where
        assert UsdGeom.GetStageMetersPerUnit(stage) == UsdGeom.GetStageMetersPerUnit(scene), where
        assert layer.defaultPrim, where
        assert stage.GetDefaultPrim().IsValid(), where
        if scene.GetDefaultPrim():
            assert stage.GetDefaultPrim().GetPath() == scene.GetDefaultPrim().GetPath(), where
        for key in ("startTimeCode", "endTimeCode", "timeCodesPerSecond", "framesPerSecond"):
            if scene.HasAuthoredMetadata(key):
                assert stage.GetMetadata(key) == scene.GetMetadata(key), (where, key)
