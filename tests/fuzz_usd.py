"""A seeded, deterministic mutation fuzzer for ``hairgi bake``, ``stitch`` and ``verify``.

Mutant ``i`` of seed ``S`` is always the same file: a real scene (the example
groom cut small, OpenUSD's conformance files, flattened) mutated at the USD
level (values, array lengths, tokens, transforms, time samples, metadata, prim
types, attributes of the wrong type, instancing, purposes, visibility, curve
ids, cameras, lights) with ``Sdf``, written as ``.usda`` or ``.usdc`` and, for
a share of them, mutated again at the byte level. Some mutants are baked
chunks instead, mutated and given to ``hairgi stitch``, or baked outputs given
to ``hairgi verify``.

Each mutant is run through the command line, in a worker process that calls
``hairgi.cli.main`` (what ``hairgi ...`` runs, without starting Python each
time) or, for every ``--subprocess-every``-th mutant, as a real ``python -m
hairgi`` subprocess. The contract checked, per mutant:

- exit 0, 1 or 2; no exception escapes ``main`` (no traceback), no Rust
  panic, no crash, no hang (``--timeout`` seconds);
- exit 0: the output opens, every float in it is finite, ``primvars:ao`` is in
  [0, 1], every Points prim has one ``ids`` entry per point;
- exit 1 or 2: nothing at the output path;
- never: a temporary file left beside the output, the input modified.

Usage::

    python tests/fuzz_usd.py run --count 5000 --jobs 2 --json fuzz.json   # the bench
    python tests/fuzz_usd.py show 123 DIR    # writes mutant 123 into DIR and prints its command

``tests/test_fuzz.py`` runs a fixed set (``IN_SUITE``) in ``make test``.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import io
import json
import math
import os
import random
import re
import shutil
import subprocess
import sys
import tempfile
import time
import traceback
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("HAIRGI_SHARED", ROOT.parent / "shared"))
CONFORMANCE = SHARED / "usd_conformance"

# The conformance files mutated (flattened: references resolved into one layer).
CONFORMANCE_SEEDS = (
    "issue2775/pinnedBsplineVaryingWidths.usda",
    "synthetic/invalidCurves.usda",
    "synthetic/missingCombos.usda",
    "testUsdAbcConversionBasisCurves/original.usda",
    "testUsdGeomBBoxCache/pointsAndCurves.usda",
    "testUsdGeomBasisCurves/basisCurves.usda",
    "testUsdGeomExtentTransform/testCurves.usda",
    "testUsdGeomPoints/points.usda",
    "testUsdImagingGLBasicDrawing/BasisCurves1.usda",
    "testUsdImagingGLBasisCurvesVaryingTopology/bunnyCurves.usda",
    "testUsdImagingGLBasisCurvesWithColor/curveWithVertexColor.usda",
    "testUsdImagingGLBasisCurvesWithNormals/curve-authored-normals.usda",
    "testUsdImagingGLBasisCurvesWithPointSizeScale/curvesWithPointSizeScale.usda",
    "testUsdImagingGLBasisCurvesWithScreenSpaceWidths/curvesWithScreenSpaceWidths.usda",
    "testUsdImagingGLCurves/basicCurves.usda",
    "testUsdImagingGLCurves/moreCurves.usda",
    "testUsdImagingGLCurves/pinnedCurves.usda",
    "testUsdImagingGLNurbsCurves/testCurves.usda",
    "testUsdImagingGLPrimvarProcessing/points_widths.usda",
    "testUsdImagingGLVaryingTopology/varying.usda",
    "testUsdSkelBakeSkinning/lbs.usda",
    "usdGeomExamples/basisCurves.usda",
)

# Cheap GI settings: a mutant with GI on still takes well under a second.
FAST_GI = ["--curve-fraction", "0.2", "--microbuffer", "4", "--light-samples", "1", "--max-solid-angle", "0.5",
           "--mesh-spacing", "0.5", "--transfer-k", "4"]
GOOD = ("exit 0", "exit 1", "exit 2")
# A mutant whose mutated layer usd-core would not export: nothing to run (counted apart).
NOT_MADE = "not made"
IN_SUITE = {"seed": 0, "count": 240, "subprocess_every": 8}

TOKENS = ("linear", "cubic", "bezier", "bspline", "catmullRom", "hermite", "power", "periodic", "pinned", "nonperiodic",
          "vertex", "varying", "uniform", "constant", "faceVarying", "", "invisible", "inherited", "guide", "proxy",
          "render", "default", "bogus token", "rightHanded", "leftHanded", "perspective", "orthographic", "Y", "Z", "W")
PRIM_TYPES = ("BasisCurves", "Mesh", "Points", "NurbsCurves", "HermiteCurves", "Xform", "Scope", "Camera", "SphereLight",
              "DomeLight", "DistantLight", "RectLight", "RenderSettings", "Material", "Shader", "Bogus", "")
NAN, INF = float("nan"), float("inf")


# ---------------------------------------------------------------- seeds


def make_seeds(folder: Path):
    """The seed scenes (flattened ``.usda`` text) and the baked chunks/outputs that
    stitch and verify mutants start from. Deterministic; made once per run."""
    from pxr import Usd

    folder.mkdir(parents=True, exist_ok=True)
    groom = folder / "groom.usda"
    subprocess.run([sys.executable, str(ROOT / "examples" / "make_groom.py"), str(groom), "--curves", "40",
                    "--cvs-per-curve", "6", "--frames", "2"], check=True, capture_output=True)
    def flat(path, name):
        layer = Usd.Stage.Open(str(path)).Flatten()
        layer.documentation = f"hairgi fuzz seed {name}"  # Flatten's names the folder: mutants must not depend on it
        return layer.ExportToString()

    seeds = {"groom": flat(groom, "groom")}
    for rel in CONFORMANCE_SEEDS:
        path = CONFORMANCE / rel
        if path.exists():
            seeds[rel] = flat(path, rel)
    for name, text in seeds.items():
        (folder / (_slug(name) + ".usda")).write_text(text)
    # Baked layers of the groom: two chunks (stitch) and a whole output with GI (verify).
    baked = {}
    for key, args in (("chunk1", ["--frames", "1", "--no-gi"]), ("chunk2", ["--frames", "2", "--no-gi"]),
                      ("gi", ["--frames", "1", *FAST_GI])):
        out = folder / f"baked_{key}.usda"
        subprocess.run([sys.executable, "-m", "hairgi", "bake", str(groom), "--out", str(out), "--no-progress", *args],
                       check=True, capture_output=True)
        baked[key] = out.read_text()
    return {"seeds": seeds, "baked": baked, "groom": str(groom)}


def _slug(name):
    return re.sub(r"[^A-Za-z0-9]+", "_", name).strip("_")


# ---------------------------------------------------------------- USD-level mutations


def _specs(layer):
    prims, attrs = [], []

    def visit(path):
        if path.IsPrimPath():
            prims.append(path)
        elif path.IsPropertyPath() and layer.GetAttributeAtPath(path) is not None:
            attrs.append(path)

    layer.Traverse(layer.pseudoRoot.path, visit)
    return prims, attrs


def _bad_number(rng, integer=False):
    if integer:
        return rng.choice((0, -1, -7, 1, 2, 3, 2**31 - 1, -(2**31), 10**6, 10**9))
    return rng.choice((NAN, INF, -INF, 0.0, -0.0, 1e30, -1e30, 1e-30, 3.0e38, -1.0, 1e6, 1e-7))


def _mutate_element(x, rng):
    from pxr import Gf

    if isinstance(x, bool):
        return not x
    if isinstance(x, int):
        return _bad_number(rng, True)
    if isinstance(x, float):
        return _bad_number(rng)
    if isinstance(x, str):
        return rng.choice(TOKENS)
    if isinstance(x, (Gf.Matrix4d, Gf.Matrix3d, Gf.Matrix2d)):
        n = {Gf.Matrix4d: 4, Gf.Matrix3d: 3, Gf.Matrix2d: 2}[type(x)]
        flat = [x[i][j] for i in range(n) for j in range(n)]
        k = rng.randrange(len(flat))
        flat[k] = _bad_number(rng)
        if rng.random() < 0.3:
            flat = [0.0] * len(flat)  # singular
        return type(x)(*flat)
    if hasattr(x, "__len__") and hasattr(x, "__getitem__"):  # Gf vectors, quaternions excluded
        comps = [float(c) for c in x]
        comps[rng.randrange(len(comps))] = _bad_number(rng)
        return type(x)(*comps)
    if hasattr(x, "path"):  # Sdf.AssetPath
        from pxr import Sdf

        return Sdf.AssetPath(rng.choice(("missing.exr", "", "/dev/null", "../../etc/passwd", "x.usda")))
    return x


def _is_array(v):
    return type(v).__module__.startswith("pxr") and type(v).__name__.endswith("Array")


def _mutate_value(v, rng):
    """A mutated copy of an attribute value: bad elements, another length, another order."""
    if _is_array(v):
        items = list(v)
        op = rng.choice(("elements", "elements", "truncate", "extend", "empty", "shuffle", "repeat", "one"))
        if op == "elements" and items:
            for _ in range(rng.choice((1, 1, 2, 5))):
                k = rng.randrange(len(items))
                items[k] = _mutate_element(items[k], rng)
        elif op == "truncate" and items:
            items = items[: rng.randrange(len(items))]
        elif op == "extend":
            items = items + (items[: rng.randint(1, 5)] if items else [])
        elif op == "empty":
            items = []
        elif op == "shuffle":
            rng.shuffle(items)
        elif op == "repeat" and items:
            items = [items[0]] * len(items)
        elif op == "one" and items:
            items = items[:1]
        return type(v)(items)
    return _mutate_element(v, rng)


def _pick_attr(layer, attrs, rng, names=None):
    pool = [a for a in attrs if names is None or a.name in names]
    return rng.choice(pool) if pool else None


def op_value(layer, prims, attrs, rng):
    path = _pick_attr(layer, attrs, rng, None if rng.random() < 0.3 else
                      {"points", "widths", "curveVertexCounts", "faceVertexCounts", "faceVertexIndices", "primvars:displayColor",
                       "normals", "xformOp:transform", "xformOp:translate", "xformOp:scale", "focalLength", "horizontalAperture",
                       "verticalAperture", "clippingRange", "inputs:intensity", "inputs:exposure", "inputs:color",
                       "primvars:displayColor:indices", "primvars:id", "holeIndices", "extent", "inputs:radius", "inputs:angle"})
    if path is None:
        return None
    spec = layer.GetAttributeAtPath(path)
    samples = layer.ListTimeSamplesForPath(path)
    if samples and (spec.default is None or rng.random() < 0.6):
        t = rng.choice(samples)
        layer.SetTimeSample(path, t, _mutate_value(layer.QueryTimeSample(path, t), rng))
        return f"value {path} @{t:g}"
    if spec.default is None:
        return None
    spec.default = _mutate_value(spec.default, rng)
    return f"value {path}"


def op_token(layer, prims, attrs, rng):
    from pxr import Sdf

    if rng.random() < 0.35:
        # An interpolation (widths, primvars, normals) as metadata.
        path = _pick_attr(layer, attrs, rng, {"widths", "normals", "primvars:displayColor", "primvars:id", "primvars:displayOpacity"})
        if path is None:
            return None
        layer.GetAttributeAtPath(path).SetInfo("interpolation", rng.choice(TOKENS))
        return f"interpolation {path}"
    pool = [a for a in attrs if layer.GetAttributeAtPath(a).typeName in (Sdf.ValueTypeNames.Token, Sdf.ValueTypeNames.TokenArray)]
    if not pool:
        return None
    path = rng.choice(pool)
    spec = layer.GetAttributeAtPath(path)
    if spec.typeName == Sdf.ValueTypeNames.TokenArray:
        spec.default = [rng.choice(TOKENS) for _ in range(rng.randint(0, 3))]
    else:
        spec.default = rng.choice(TOKENS)
    return f"token {path}"


def op_transform(layer, prims, attrs, rng):
    from pxr import Gf, Sdf

    pool = [p for p in prims if layer.GetPrimAtPath(p).typeName not in ("", "Scope", "Material", "Shader")]
    if not pool:
        return None
    prim = layer.GetPrimAtPath(rng.choice(pool))
    kind = rng.choice(("matrix", "matrix", "scale", "order", "samples"))
    if kind == "order":
        order = Sdf.AttributeSpec(prim, "xformOpOrder", Sdf.ValueTypeNames.TokenArray, Sdf.VariabilityUniform) \
            if "xformOpOrder" not in prim.attributes else prim.attributes["xformOpOrder"]
        order.default = rng.choice((["xformOp:missing"], ["xformOp:transform", "xformOp:transform"], ["!resetXformStack!"], ["bogus"]))
        return f"xformOpOrder {prim.path}"
    name = "xformOp:scale" if kind == "scale" else "xformOp:transform"
    type_name = Sdf.ValueTypeNames.Float3 if kind == "scale" else Sdf.ValueTypeNames.Matrix4d
    attr = prim.attributes[name] if name in prim.attributes else Sdf.AttributeSpec(prim, name, type_name)
    if kind == "scale":
        attr.default = Gf.Vec3f(*(rng.choice((0.0, 1e-30, 1e30, -1.0, NAN, 1.0)) for _ in range(3)))
    else:
        s = rng.choice((0.0, 1e-20, 1e20, -1.0, NAN, INF, 1.0))
        attr.default = Gf.Matrix4d(s, 0, 0, 0, 0, rng.choice((s, 1.0)), 0, 0, 0, 0, s, 0,
                                   rng.choice((0.0, 1e8, NAN)), 0, 0, rng.choice((1.0, 0.0, 1.0)))
    if kind == "samples":
        layer.SetTimeSample(attr.path, 1.0, Gf.Matrix4d(1))
        layer.SetTimeSample(attr.path, 2.0, Gf.Matrix4d(rng.choice((0.0, NAN, 1e30))))
    order = prim.attributes["xformOpOrder"] if "xformOpOrder" in prim.attributes else \
        Sdf.AttributeSpec(prim, "xformOpOrder", Sdf.ValueTypeNames.TokenArray, Sdf.VariabilityUniform)
    order.default = list(order.default or []) + [name] if rng.random() < 0.5 else [name]
    return f"transform {kind} {prim.path}"


def op_time_samples(layer, prims, attrs, rng):
    from pxr import Sdf

    path = _pick_attr(layer, attrs, rng)
    if path is None:
        return None
    spec = layer.GetAttributeAtPath(path)
    value = spec.default
    samples = layer.ListTimeSamplesForPath(path)
    kind = rng.choice(("to_samples", "clear", "block", "odd_times", "other_length"))
    if kind == "to_samples" and value is not None:
        for t in rng.sample((-1e6, -1.0, 0.0, 0.5, 1.0, 1.5, 2.0, 3.0, 1e9), 3):
            layer.SetTimeSample(path, t, value if rng.random() < 0.5 else _mutate_value(value, rng))
        if rng.random() < 0.5:
            spec.ClearDefaultValue()
    elif kind == "clear":
        spec.ClearInfo("timeSamples")
        spec.ClearDefaultValue()
    elif kind == "block":
        if samples:
            layer.SetTimeSample(path, rng.choice(samples), Sdf.ValueBlock())
        else:
            spec.default = Sdf.ValueBlock()
    elif kind == "odd_times" and samples:
        v = layer.QueryTimeSample(path, samples[0])
        spec.ClearInfo("timeSamples")
        layer.SetTimeSample(path, rng.choice((-1e9, 1e9, 0.001, -0.5)), v)
    elif kind == "other_length" and (samples or value is not None):
        base = layer.QueryTimeSample(path, samples[-1]) if samples else value
        if not _is_array(base):
            return None
        layer.SetTimeSample(path, rng.choice((1.0, 2.0)), type(base)(list(base)[: max(0, len(base) - rng.randint(1, 4))]))
    else:
        return None
    return f"time samples {kind} {path}"


def op_metadata(layer, prims, attrs, rng):
    key = rng.choice(("startTimeCode", "endTimeCode", "range", "timeCodesPerSecond", "framesPerSecond", "metersPerUnit",
                      "upAxis", "defaultPrim", "active", "specifier", "kind", "renderSettingsPrimPath"))
    if key in ("startTimeCode", "endTimeCode"):
        setattr(layer, key, rng.choice((-1e6, -1.0, 0.0, 1.5, 2.0, 1e5, 3.0)))
    elif key == "range":
        start = rng.choice((0.0, 1.0, -5.0, 1001.0))
        layer.startTimeCode, layer.endTimeCode = start, start + rng.choice((-1.0, 0.0, 0.25, 2.0, 1e7, 1e12))
    elif key in ("timeCodesPerSecond", "framesPerSecond"):
        setattr(layer, key, rng.choice((0.0, -24.0, 1e-9, 1e9)))
    elif key == "metersPerUnit":
        layer.pseudoRoot.SetInfo("metersPerUnit", rng.choice((0.0, -1.0, 1e-30, 1e30, NAN)))
    elif key == "upAxis":
        layer.pseudoRoot.SetInfo("upAxis", rng.choice(("W", "", "z", "X")))
    elif key == "defaultPrim":
        layer.defaultPrim = rng.choice(("Missing", "", "World"))
    elif key == "renderSettingsPrimPath":
        layer.pseudoRoot.SetInfo("renderSettingsPrimPath", rng.choice(("/Missing", "/World", "not a path")))
    else:
        if not prims:
            return None
        prim = layer.GetPrimAtPath(rng.choice(prims))
        from pxr import Sdf

        if key == "active":
            prim.active = False
        elif key == "specifier":
            prim.specifier = rng.choice((Sdf.SpecifierOver, Sdf.SpecifierClass))
        else:
            prim.kind = rng.choice(("component", "subcomponent", "bogus", "assembly"))
        return f"metadata {key} {prim.path}"
    return f"metadata {key}"


def op_prim_type(layer, prims, attrs, rng):
    if not prims:
        return None
    prim = layer.GetPrimAtPath(rng.choice(prims))
    prim.typeName = rng.choice(PRIM_TYPES)
    return f"type {prim.path} -> {prim.typeName!r}"


WRONG_TYPES = None


def _wrong_types():
    from pxr import Gf, Sdf

    t = Sdf.ValueTypeNames
    return [(t.Int, 3), (t.IntArray, [1, 2, 3]), (t.Float, 1.0), (t.FloatArray, [0.5] * 4), (t.Double3Array, [(0, 0, 0), (1, 1, 1)]),
            (t.Point3fArray, [(0, 0, 0)]), (t.String, "x"), (t.Token, "cubic"), (t.TokenArray, ["a", "b"]),
            (t.Matrix4d, Gf.Matrix4d(1)), (t.Bool, True), (t.Int64Array, [1, 2]), (t.HalfArray, [0.5, 0.25]),
            (t.Color3fArray, [(1, 0, 0)]), (t.Float2Array, [(0, 0)]), (t.Asset, Sdf.AssetPath("missing.exr")),
            (t.UIntArray, [4, 4]), (t.DoubleArray, [1.0, 2.0]), (t.Int2, (1, 2)), (t.StringArray, ["a"])]


def op_wrong_type(layer, prims, attrs, rng):
    from pxr import Sdf

    path = _pick_attr(layer, attrs, rng, None if rng.random() < 0.2 else
                      {"points", "widths", "curveVertexCounts", "type", "basis", "wrap", "primvars:displayColor", "normals",
                       "faceVertexCounts", "faceVertexIndices", "visibility", "purpose", "primvars:id", "xformOp:transform",
                       "focalLength", "clippingRange", "inputs:intensity", "inputs:color", "inputs:texture:file", "resolution"})
    if path is None:
        return None
    spec = layer.GetAttributeAtPath(path)
    prim = layer.GetPrimAtPath(path.GetPrimPath())
    interp = spec.GetInfo("interpolation") if spec.HasInfo("interpolation") else None
    samples = layer.ListTimeSamplesForPath(path)
    type_name, value = rng.choice(_wrong_types())
    name = spec.name
    prim.RemoveProperty(spec)
    new = Sdf.AttributeSpec(prim, name, type_name)
    if samples and rng.random() < 0.5:
        for t in samples[:2]:
            layer.SetTimeSample(new.path, t, value)
    else:
        new.default = value
    if interp is not None:
        new.SetInfo("interpolation", interp)
    return f"wrong type {path} -> {type_name}"


def op_instancing(layer, prims, attrs, rng):
    from pxr import Sdf

    if not prims:
        return None
    target = layer.GetPrimAtPath(rng.choice(prims))
    kind = rng.choice(("instanceable", "reference", "reference", "cycle", "missing_file"))
    if kind == "instanceable":
        target.instanceable = True
        return f"instanceable {target.path}"
    root_name = f"Fuzz{rng.randrange(1000)}"
    if kind == "cycle":
        holder = target
        ref = Sdf.Reference("", target.path.GetPrefixes()[0])
    else:
        holder = Sdf.PrimSpec(layer.pseudoRoot, root_name, Sdf.SpecifierDef, "Xform")
        ref = Sdf.Reference("missing_file.usda" if kind == "missing_file" else "", target.path)
        holder.instanceable = rng.random() < 0.7
    holder.referenceList.Prepend(ref)
    return f"{kind} {holder.path} -> {target.path}"


def op_purpose_visibility(layer, prims, attrs, rng):
    from pxr import Sdf

    if not prims:
        return None
    prim = layer.GetPrimAtPath(rng.choice(prims))
    name = rng.choice(("purpose", "visibility"))
    attr = prim.attributes[name] if name in prim.attributes else \
        Sdf.AttributeSpec(prim, name, Sdf.ValueTypeNames.Token, Sdf.VariabilityUniform if name == "purpose" else Sdf.VariabilityVarying)
    values = ("default", "render", "proxy", "guide", "bogus") if name == "purpose" else ("inherited", "invisible", "bogus", "")
    if name == "visibility" and rng.random() < 0.4:
        layer.SetTimeSample(attr.path, 1.0, "invisible")
        layer.SetTimeSample(attr.path, 2.0, "inherited")
    else:
        attr.default = rng.choice(values)
    return f"{name} {prim.path}"


def op_remove(layer, prims, attrs, rng):
    if rng.random() < 0.7 and attrs:
        path = rng.choice(attrs)
        prim = layer.GetPrimAtPath(path.GetPrimPath())
        prim.RemoveProperty(layer.GetAttributeAtPath(path))
        return f"remove {path}"
    if not prims:
        return None
    path = rng.choice(prims)
    parent = layer.GetPrimAtPath(path.GetParentPath()) if path.GetParentPath() != path.absoluteRootPath else layer.pseudoRoot
    del parent.nameChildren[path.name]
    return f"remove {path}"


def op_add(layer, prims, attrs, rng):
    """A camera, a light, a render settings prim or a curve-id primvar, with odd values."""
    from pxr import Gf, Sdf

    t = Sdf.ValueTypeNames
    kind = rng.choice(("camera", "light", "settings", "curve_ids"))
    if kind == "curve_ids":
        curves = [p for p in prims if layer.GetPrimAtPath(p).typeName == "BasisCurves"]
        if not curves:
            return None
        prim = layer.GetPrimAtPath(rng.choice(curves))
        n = len(prim.attributes["curveVertexCounts"].default or []) if "curveVertexCounts" in prim.attributes else 3
        ids = rng.choice(([7] * n, list(range(n))[::-1], list(range(n + 2)), [-(2**40)] * n, []))
        a = Sdf.AttributeSpec(prim, rng.choice(("primvars:id", "primvars:strandId")), rng.choice((t.IntArray, t.Int64Array, t.FloatArray)))
        try:
            a.default = ids
        except Exception:
            a.default = [float(i) for i in ids]
        a.SetInfo("interpolation", rng.choice(("uniform", "uniform", "vertex", "constant")))
        return f"curve ids {prim.path}"
    name = f"Fuzz{kind.title()}{rng.randrange(100)}"
    if kind == "camera":
        prim = Sdf.PrimSpec(layer.pseudoRoot, name, Sdf.SpecifierDef, "Camera")
        for attr_name, type_name, value in (("focalLength", t.Float, rng.choice((0.0, -50.0, 1e-9, 1e9, NAN))),
                                            ("horizontalAperture", t.Float, rng.choice((0.0, 20.0, -1.0))),
                                            ("clippingRange", t.Float2, Gf.Vec2f(rng.choice((0.0, 10.0)), rng.choice((0.0, 1.0, 1e30)))),
                                            ("projection", t.Token, rng.choice(("perspective", "orthographic", "bogus")))):
            Sdf.AttributeSpec(prim, attr_name, type_name).default = value
    elif kind == "light":
        prim = Sdf.PrimSpec(layer.pseudoRoot, name, Sdf.SpecifierDef, rng.choice(("SphereLight", "DomeLight", "DistantLight", "RectLight")))
        Sdf.AttributeSpec(prim, "inputs:intensity", t.Float).default = rng.choice((NAN, INF, -1.0, 1e30, 1.0))
        Sdf.AttributeSpec(prim, "inputs:exposure", t.Float).default = rng.choice((0.0, 1e4, -1e4))
        Sdf.AttributeSpec(prim, "inputs:radius", t.Float).default = rng.choice((0.0, -1.0, NAN, 1e20))
        if prim.typeName == "DomeLight":
            Sdf.AttributeSpec(prim, "inputs:texture:file", t.Asset).default = Sdf.AssetPath(rng.choice(("missing.exr", "groom.usda", "")))
    else:
        prim = Sdf.PrimSpec(layer.pseudoRoot, name, Sdf.SpecifierDef, "RenderSettings")
        Sdf.AttributeSpec(prim, "resolution", t.Int2).default = Gf.Vec2i(rng.choice((0, -5, 1, 100000)), rng.choice((0, 1, 1080)))
        rel = Sdf.RelationshipSpec(prim, "camera")
        rel.targetPathList.Prepend(rng.choice(prims) if prims else Sdf.Path("/Missing"))
    return f"add {kind} {prim.path}"


USD_OPS = {
    "value": op_value, "token": op_token, "transform": op_transform, "time_samples": op_time_samples,
    "metadata": op_metadata, "prim_type": op_prim_type, "wrong_type": op_wrong_type, "instancing": op_instancing,
    "purpose_visibility": op_purpose_visibility, "remove": op_remove, "add": op_add,
}
# Relative weights: the reader's values and types most.
OP_WEIGHTS = {"value": 5, "token": 2, "transform": 2, "time_samples": 2, "metadata": 2, "prim_type": 1, "wrong_type": 3,
              "instancing": 1, "purpose_visibility": 1, "remove": 1, "add": 1}


def mutate_layer(text, rng, n_ops):
    """The layer of ``text`` with ``n_ops`` USD-level mutations; returns (layer, [descriptions])."""
    from pxr import Sdf

    layer = Sdf.Layer.CreateAnonymous(".usda")
    layer.ImportFromString(text)
    done = []
    names, weights = zip(*OP_WEIGHTS.items())
    attempts = 0
    while len(done) < n_ops and attempts < 5 * n_ops:
        attempts += 1
        name = rng.choices(names, weights)[0]
        prims, attrs = _specs(layer)
        try:
            what = USD_OPS[name](layer, prims, attrs, rng)
        except Exception as exc:  # Sdf refused this edit (a value of the wrong type, say): try another
            what = None
            if os.environ.get("HAIRGI_FUZZ_DEBUG"):
                print(f"op {name} refused: {exc}", file=sys.stderr)
        if what:
            done.append(f"{name}: {what}")
    return layer, done


# ---------------------------------------------------------------- byte-level mutations


_NUMBER = re.compile(rb"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")


def mutate_bytes(data: bytes, rng, text: bool):
    data = bytearray(data)
    ops = []
    for _ in range(rng.choice((1, 1, 2, 3))):
        kind = rng.choice(("number", "number", "line", "dup_line", "flip", "truncate", "insert") if text else
                          ("flip", "flip", "flip", "truncate", "zero", "dup", "insert"))
        if not data:
            break
        if kind == "number":
            found = list(_NUMBER.finditer(data))
            if not found:
                continue
            m = rng.choice(found)
            data[m.start():m.end()] = rng.choice((b"nan", b"inf", b"-inf", b"1e39", b"-1", b"0", b"99999999999", b"3.5", b"-0"))
        elif kind in ("line", "dup_line"):
            lines = bytes(data).split(b"\n")
            k = rng.randrange(len(lines))
            if kind == "line":
                del lines[k]
            else:
                lines.insert(k, lines[k])
            data = bytearray(b"\n".join(lines))
        elif kind == "flip":
            for _ in range(rng.choice((1, 2, 8))):
                data[rng.randrange(len(data))] = rng.randrange(256)
        elif kind == "truncate":
            del data[rng.randrange(len(data)):]
        elif kind == "zero":
            k = rng.randrange(len(data))
            data[k:k + 64] = bytes(len(data[k:k + 64]))
        elif kind == "dup":
            k = rng.randrange(len(data))
            data[k:k] = data[k:k + 128]
        elif kind == "insert":
            k = rng.randrange(len(data) + 1)
            data[k:k] = rng.choice((b"(", b")", b"\x00", b"{", b"def Xform \"\"", b"[", b"\xff\xfe"))
        ops.append(f"bytes: {kind}")
    return bytes(data), ops


# ---------------------------------------------------------------- one mutant


def make_mutant(seed, i, material, folder: Path):
    """Writes mutant ``i`` into ``folder``; returns its description: the command
    (argv after ``hairgi``), the output path (or None), the files it must not change."""
    rng = random.Random(f"hairgi-fuzz:{seed}:{i}")
    folder.mkdir(parents=True, exist_ok=True)
    kind = rng.choices(("bake", "stitch", "verify"), (86, 8, 6))[0]
    n_ops = rng.choice((1, 1, 1, 2, 2, 3))
    byte_level = rng.random() < 0.25
    ext = rng.choice((".usda", ".usda", ".usdc"))
    desc = {"i": i, "seed": seed, "kind": kind, "mutations": []}

    def write(layer, name, base_ext):
        path = folder / (name + base_ext)
        if not layer.Export(str(path)):
            raise RuntimeError(f"{path}: could not export the mutated layer")
        if byte_level:
            data, ops = mutate_bytes(path.read_bytes(), rng, text=base_ext == ".usda")
            path.write_bytes(data)
            desc["mutations"] += ops
        return path

    if kind == "bake":
        names = sorted(material["seeds"])
        # The groom (meshes, camera, lights, animation) a third of the time.
        seed_name = "groom" if rng.random() < 0.35 else rng.choice(names)
        layer, ops = mutate_layer(material["seeds"][seed_name], rng, n_ops)
        desc["mutations"] += ops
        src = write(layer, "scene", ext)
        out = folder / ("gi" + rng.choice((".usda", ".usdc")))
        argv = ["bake", str(src), "--out", str(out), "--no-progress", "--threads", str(rng.choice((1, 2)))]
        if rng.random() < 0.3:
            argv += ["--report", str(folder / "report.json")]
        if rng.random() < 0.35:
            argv += FAST_GI
        else:
            argv += ["--no-gi"] + (["--no-filter"] if rng.random() < 0.3 else [])
        if rng.random() < 0.15:
            argv += ["--strict"]
        if rng.random() < 0.15:
            argv += ["--frames", rng.choice(("1", "1:2", "0,1.5", "2"))]
        desc.update(seed_scene=seed_name, inputs=[str(src)])
    elif kind == "stitch":
        from pxr import Sdf

        which = rng.choice(("chunk1", "chunk2"))
        layer, ops = mutate_layer(material["baked"][which], rng, n_ops)
        desc["mutations"] += ops
        bad = write(layer, which, ext)
        other = folder / ("chunk2.usda" if which == "chunk1" else "chunk1.usda")
        good = Sdf.Layer.CreateAnonymous(".usda")
        good.ImportFromString(material["baked"]["chunk2" if which == "chunk1" else "chunk1"])
        good.Export(str(other))
        # The chunks sublayer the groom relative to their folder: put it there.
        shutil.copy(material["groom"], folder / "groom.usda")
        out = folder / ("stitched" + rng.choice((".usda", ".usdc")))
        argv = ["stitch", str(out), str(bad), str(other)]
        if rng.random() < 0.3:
            argv += ["--frames", rng.choice(("1:2", "1", "1,2,3"))]
        desc.update(seed_scene=which, inputs=[str(bad), str(other)])
    else:
        from pxr import Sdf

        mutate_output = rng.random() < 0.5
        if mutate_output:
            layer, ops = mutate_layer(material["baked"]["gi"], rng, n_ops)
            desc["mutations"] += ops
            baked = write(layer, "baked", ext)
            scene = folder / "groom.usda"
            shutil.copy(material["groom"], scene)
        else:
            layer, ops = mutate_layer(material["seeds"]["groom"], rng, n_ops)
            desc["mutations"] += ops
            scene = write(layer, "groom", ".usda")  # the baked layer sublayers groom.usda
            baked = folder / "baked.usda"
            good = Sdf.Layer.CreateAnonymous(".usda")
            good.ImportFromString(material["baked"]["gi"])
            good.Export(str(baked))
        out = None
        argv = ["verify", str(scene), str(baked), "--samples", "3", "--rays", "8"]
        if rng.random() < 0.3:
            out = folder / "verify.json"
            argv += ["--json", str(out)]
        desc.update(seed_scene="verify " + ("output" if mutate_output else "scene"), inputs=[str(scene), str(baked)])
    desc["argv"] = argv
    desc["out"] = str(out) if out is not None else None
    return desc


# ---------------------------------------------------------------- checks


def _digest(paths):
    return {p: hashlib.sha256(Path(p).read_bytes()).hexdigest() for p in paths if Path(p).exists()}


def check_output(path):
    """Problems with an output layer: it must open, hold only finite floats, ao in [0, 1]
    and one id per point on every Points prim."""
    from pxr import Sdf, Usd
    import numpy as np

    if path.endswith(".json"):
        try:
            json.loads(Path(path).read_text(), parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))
        except ValueError as exc:
            return [f"{path}: not strict JSON ({exc})"]
        return []
    problems = []
    try:
        layer = Sdf.Layer.OpenAsAnonymous(path)
    except Exception as exc:  # noqa: BLE001  pxr: the output does not parse
        return [f"{path}: does not open ({str(exc).strip().splitlines()[-1][:200]})"]
    if layer is None:
        return [f"{path}: does not open"]
    if Usd.Stage.Open(layer) is None:
        problems.append(f"{path}: does not open as a stage")
    paths = []
    layer.Traverse(layer.pseudoRoot.path, paths.append)
    for p in paths:
        if not p.IsPropertyPath():
            continue
        spec = layer.GetAttributeAtPath(p)
        if spec is None:
            continue
        values = [(None, spec.default)] if spec.default is not None else []
        values += [(t, layer.QueryTimeSample(p, t)) for t in layer.ListTimeSamplesForPath(p)]
        for t, v in values:
            try:
                a = np.asarray(v, dtype=np.float64)
            except (TypeError, ValueError):
                continue
            if a.dtype.kind != "f" or not a.size:
                continue
            if not np.all(np.isfinite(a)):
                problems.append(f"{p} @{t}: non-finite value")
            if p.name == "primvars:ao" and not (np.all(a >= 0.0) and np.all(a <= 1.0)):
                problems.append(f"{p} @{t}: ao outside [0, 1] ({a.min()}, {a.max()})")
    for p in paths:
        if p.IsPrimPath() and layer.GetPrimAtPath(p).typeName == "Points":
            pts, ids = p.AppendProperty("points"), p.AppendProperty("ids")
            pts_spec = layer.GetAttributeAtPath(pts)
            for t in layer.ListTimeSamplesForPath(pts) or [None]:
                n = len(layer.QueryTimeSample(pts, t) if t is not None else ((pts_spec.default if pts_spec else None) or []))
                id_spec = layer.GetAttributeAtPath(ids)
                got = None if id_spec is None else (layer.QueryTimeSample(ids, t) if t is not None else id_spec.default)
                if got is None or len(got) != n:
                    problems.append(f"{p} @{t}: {n} points, ids {None if got is None else len(got)}")
    return problems


def classify(desc, code, escaped, stderr, elapsed, digests_before):
    """The outcome of one mutant: ``exit N`` when every check passed, else what failed."""
    out = desc["out"]
    if escaped:
        return "panic" if "PanicException" in escaped or "panicked" in escaped else "traceback", escaped[-2000:]
    if "Traceback (most recent call last)" in stderr:
        return "traceback", stderr[-2000:]
    if "panicked at" in stderr:
        return "panic", stderr[-2000:]
    if code not in (0, 1, 2):
        return ("crash" if code is None or code < 0 else f"bad exit {code}"), stderr[-2000:]
    if _digest(desc["inputs"]) != digests_before:
        return "input modified", ""
    folder = Path(desc["inputs"][0]).parent
    temps = [p.name for p in folder.iterdir() if ".tmp-" in p.name]
    if temps:
        return "temporary file left", ", ".join(temps)
    if code != 0 and out and Path(out).exists():
        return "output on error", stderr[-2000:]
    if code == 0 and out:
        if not Path(out).exists():
            return "no output", stderr[-2000:]
        problems = check_output(out)
        if problems:
            return "bad output", "; ".join(problems[:5])
    return f"exit {code}", ""


def run_in_process(desc):
    """``hairgi.cli.main(argv)`` here; returns (exit code, escaped exception text, stderr)."""
    from hairgi import cli

    err = io.StringIO()
    escaped = ""
    code = None
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            code = cli.main(desc["argv"])
        except SystemExit as exc:  # argparse
            code = exc.code if isinstance(exc.code, int) else 2
        except BaseException:  # noqa: BLE001  what the fuzzer is looking for
            escaped = traceback.format_exc()
    return code, escaped, err.getvalue()


def run_subprocess(desc, timeout):
    try:
        proc = subprocess.run([sys.executable, "-m", "hairgi", *desc["argv"]], capture_output=True, text=True, timeout=timeout,
                              cwd=Path(desc["inputs"][0]).parent)
    except subprocess.TimeoutExpired as exc:
        return "hang", (exc.stderr or b"")[-2000:] if isinstance(exc.stderr, bytes) else str(exc.stderr)[-2000:]
    return proc.returncode, proc.stderr


# ---------------------------------------------------------------- the worker and the driver


def worker(args):
    """Runs mutants ``args.first ..`` in this process, one JSON line each to ``args.results``."""
    material = json.loads(Path(args.material).read_text())
    work = Path(args.work)
    with open(args.results, "a", encoding="utf-8") as results:
        for i in json.loads(args.ids):
            folder = work / f"m{i:06d}"
            if folder.exists():
                shutil.rmtree(folder)
            try:
                desc = make_mutant(args.seed, i, material, folder)
            except Exception as exc:  # noqa: BLE001  usd-core refused to write the mutated layer
                results.write(json.dumps({"i": i, "outcome": NOT_MADE, "mode": "-", "kind": "?", "seed_scene": "?", "mutations": [],
                                          "argv": [], "seconds": 0.0, "message": "", "detail": repr(exc)[:500]}) + "\n")
                results.flush()
                shutil.rmtree(folder, ignore_errors=True)
                continue
            results.write(json.dumps({"start": i, "kind": desc["kind"], "seed_scene": desc["seed_scene"],
                                      "mutations": desc["mutations"], "argv": desc["argv"]}) + "\n")
            results.flush()
            before = _digest(desc["inputs"])
            t0 = time.perf_counter()
            if args.subprocess_every and i % args.subprocess_every == 0:
                code, stderr = run_subprocess(desc, args.timeout)
                escaped = ""
                mode = "subprocess"
            else:
                code, escaped, stderr = run_in_process(desc)
                mode = "in-process"
            elapsed = time.perf_counter() - t0
            if code == "hang":
                outcome, detail = "hang", stderr
            else:
                try:
                    outcome, detail = classify(desc, code, escaped, stderr, elapsed, before)
                except Exception:  # noqa: BLE001  e.g. an output that crashes the checker: look at it
                    outcome, detail = "check failed", traceback.format_exc()[-2000:]
            rec = {"i": i, "outcome": outcome, "mode": mode, "kind": desc["kind"], "seed_scene": desc["seed_scene"],
                   "mutations": desc["mutations"], "argv": desc["argv"], "seconds": round(elapsed, 3),
                   "message": _last_error_line(stderr), "detail": detail}
            results.write(json.dumps(rec) + "\n")
            results.flush()
            if outcome in GOOD:
                shutil.rmtree(folder, ignore_errors=True)


def _last_error_line(stderr):
    lines = [ln for ln in (stderr or "").splitlines() if ln.startswith("hairgi")]
    return lines[-1][:300] if lines else ""


def run(seed=0, count=200, start=0, jobs=1, subprocess_every=10, timeout=60.0, work=None, keep=False, log=None):
    """Runs mutants ``start .. start + count``; returns their records, in order.

    Mutants run in ``jobs`` worker processes; a worker that dies (a crash) or
    stalls on one mutant for ``timeout`` seconds (a hang) is killed, the mutant
    recorded as such, and a new worker takes the rest."""
    work = Path(work or tempfile.mkdtemp(prefix="hairgi-fuzz-"))
    work.mkdir(parents=True, exist_ok=True)
    material_path = work / "material.json"
    if not material_path.exists():
        material_path.write_text(json.dumps(make_seeds(work / "seeds")))
    todo = list(range(start, start + count))
    shares = [todo[k::jobs] for k in range(jobs)]
    records = {}
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT / "tests"), os.environ.get("PYTHONPATH")])))

    class Worker:
        def __init__(self, k, ids):
            self.k, self.ids = k, list(ids)
            self.results = work / f"results_{k}_{len(records)}_{time.monotonic_ns()}.jsonl"
            self.results.touch()
            self.offset = 0
            self.current, self.since, self.desc = None, time.monotonic(), {}
            self.proc = subprocess.Popen(
                [sys.executable, str(Path(__file__).resolve()), "worker", "--seed", str(seed), "--ids", json.dumps(self.ids),
                 "--material", str(material_path), "--work", str(work), "--results", str(self.results),
                 "--subprocess-every", str(subprocess_every), "--timeout", str(timeout)],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)

        def poll(self):
            with open(self.results, encoding="utf-8") as f:
                f.seek(self.offset)
                chunk = f.read()
            complete = chunk[: chunk.rfind("\n") + 1]
            self.offset += len(complete.encode())
            for line in complete.splitlines():
                rec = json.loads(line)
                if "start" in rec:
                    self.current, self.since, self.desc = rec["start"], time.monotonic(), rec
                else:
                    records[rec["i"]] = rec
                    self.ids.remove(rec["i"])
                    self.current = None
                    if log:
                        log(rec)

    def fail(w, outcome):
        i = w.current if w.current is not None else w.ids[0]
        d = w.desc if w.current is not None else {}
        records[i] = {"i": i, "outcome": outcome, "mode": "in-process", "kind": d.get("kind", "?"),
                      "seed_scene": d.get("seed_scene", "?"), "mutations": d.get("mutations", []), "argv": d.get("argv", []),
                      "seconds": round(time.monotonic() - w.since, 3), "message": "", "detail": f"worker exit {w.proc.returncode}"}
        if log:
            log(records[i])
        w.ids.remove(i)

    workers = [Worker(k, s) for k, s in enumerate(shares) if s]
    while workers:
        time.sleep(0.05)
        for w in list(workers):
            w.poll()
            stalled = w.current is not None and time.monotonic() - w.since > timeout + 30
            if stalled:
                w.proc.kill()
                w.proc.wait()
                w.poll()
                fail(w, "hang")
            elif w.proc.poll() is not None:
                w.poll()
                if w.ids:
                    fail(w, "crash")
            else:
                continue
            workers.remove(w)
            if w.ids:
                workers.append(Worker(w.k, w.ids))
    if not keep:
        for rec in records.values():
            if rec["outcome"] in GOOD + (NOT_MADE,):
                shutil.rmtree(work / f"m{rec['i']:06d}", ignore_errors=True)
    return [records[i] for i in todo], work


def summary(records):
    return dict(sorted(Counter(r["outcome"] for r in records).items()))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="run mutants and print the count per outcome")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--count", type=int, default=200)
    r.add_argument("--start", type=int, default=0)
    r.add_argument("--jobs", type=int, default=1)
    r.add_argument("--subprocess-every", type=int, default=10, help="every N-th mutant as a real subprocess (0: none)")
    r.add_argument("--timeout", type=float, default=60.0, help="seconds a mutant may take before it counts as a hang")
    r.add_argument("--work", help="folder for mutants (default: a new temporary folder); failing mutants stay there")
    r.add_argument("--json", help="write every mutant's record and the summary here")
    s = sub.add_parser("show", help="write one mutant into a folder and print its command")
    s.add_argument("i", type=int)
    s.add_argument("folder")
    s.add_argument("--seed", type=int, default=0)
    w = sub.add_parser("worker")
    for name in ("--ids", "--material", "--work", "--results"):
        w.add_argument(name, required=True)
    w.add_argument("--seed", type=int, required=True)
    w.add_argument("--subprocess-every", type=int, default=10)
    w.add_argument("--timeout", type=float, default=60.0)
    args = p.parse_args(argv)
    if args.cmd == "worker":
        worker(args)
        return 0
    if args.cmd == "show":
        folder = Path(args.folder)
        material = make_seeds(folder / "seeds")
        desc = make_mutant(args.seed, args.i, material, folder / f"m{args.i:06d}")
        print("\n".join(desc["mutations"]))
        print("hairgi " + " ".join(desc["argv"]))
        return 0
    t0 = time.perf_counter()

    def log(rec):
        if rec["outcome"] not in GOOD + (NOT_MADE,):
            print(f"mutant {rec['i']}: {rec['outcome']} ({rec['kind']} {rec['seed_scene']}; {'; '.join(rec['mutations'])})\n"
                  f"  {rec['detail'][-600:]}", flush=True)

    records, work = run(args.seed, args.count, args.start, args.jobs, args.subprocess_every, args.timeout, args.work, log=log)
    seconds = time.perf_counter() - t0
    counts = summary(records)
    print(json.dumps({"seed": args.seed, "start": args.start, "count": args.count, "seconds": round(seconds, 1), "outcomes": counts,
                      "modes": dict(Counter(r["mode"] for r in records)), "kinds": dict(Counter(r["kind"] for r in records)),
                      "work": str(work)}, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps({"outcomes": counts, "seconds": seconds, "records": records}, indent=1))
    return 0 if all(k in GOOD + (NOT_MADE,) for k in counts) else 1


if __name__ == "__main__":
    sys.exit(main())
