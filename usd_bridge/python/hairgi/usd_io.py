"""USD reading and writing for a run (``schema.py`` holds our API schemas,
``groundtruth.py``/``verify.py`` the Embree reference).

Reading turns a ``Usd.Stage`` at one time code into a plain ``dict`` of numpy
arrays (the shape ``hairgi._core`` expects, see ``_core.pyi``). Writing turns the
core's results into an ``Sdf.Layer`` that sublayers the input.

Arrays cross into Rust as contiguous numpy buffers made from USD's Vt arrays
through the buffer protocol: never element by element in Python.
"""

from __future__ import annotations

import math
import os
import signal
import tempfile
import threading
from dataclasses import dataclass, field

import numpy as np
from pxr import Gf, Sdf, Tf, Usd, UsdGeom, UsdLux, UsdRender, UsdShade, Vt

from . import schema
from .errors import InputError, Interrupted

# Per-curve identity primvars we accept, in order of preference (uniform ints).
CURVE_ID_PRIMVARS = ("id", "ids", "curveId", "curve_id", "hairId", "strandId")
_CURVE_TYPES = ("linear", "cubic")
_CURVE_BASES = ("bezier", "bspline", "catmullRom")
_CURVE_WRAPS = ("nonperiodic", "periodic", "pinned")
_INTERPOLATIONS = ("constant", "uniform", "varying", "vertex", "faceVarying")
_SKIPPED_CURVE_TYPES = ("NurbsCurves", "HermiteCurves", "NurbsPatch")


@dataclass
class Selection:
    """Which prims take part: what ``--hair``, ``--collide`` and ``--camera`` said."""

    hair: list = field(default_factory=list)  # Sdf.Path roots; empty: every BasisCurves
    collide: list = field(default_factory=list)  # Sdf.Path roots; empty: every Mesh
    camera: str | None = None


@dataclass
class SceneIndex:
    """The prims of a stage sorted by role, found once per run."""

    hair: list  # Usd.Prim (BasisCurves)
    meshes: list  # (Usd.Prim, collide: bool)
    camera: Usd.Prim | None
    lights: list  # Usd.Prim
    resolution: tuple[int, int] | None
    left_out: list  # {"prim", "reason"} for the report
    # The render settings prim the resolution came from; None: no usable one.
    resolution_prim: str | None = None
    up_axis: str = "Y"
    # --dome-pole: how a plain DomeLight is oriented ("y", the schema's, or "z");
    # None: the schema's, with a warning in a Z-up stage (read_light).
    dome_pole: str | None = None
    # bake.default_width in force, scene units (the missing-widths warning names it).
    default_width: float | None = None
    # Dome textures read this run: resolved path -> texels or the reason they
    # cannot be read (each file is read once, not once per frame).
    textures: dict = field(default_factory=dict)


def stage_label(stage) -> str:
    layer = stage.GetRootLayer()
    return layer.realPath or layer.identifier


def open_stage(path: str):
    if not os.path.exists(path):
        raise InputError(f"{path}: no such file")
    try:
        stage = Usd.Stage.Open(path)
    except Exception as exc:  # pxr raises Tf.ErrorException
        raise InputError(f"{path}: not a USD file that usd-core can open ({_first_line(exc)})") from exc
    if stage is None:
        raise InputError(f"{path}: not a USD file that usd-core can open")
    return stage


def _first_line(exc) -> str:
    text = error_text(exc).strip().splitlines()
    return text[-1].strip() if text else type(exc).__name__


def _prim_at(stage, path: str, flag: str):
    try:
        sdf_path = Sdf.Path(path)
    except Exception:
        sdf_path = Sdf.Path()
    if sdf_path.isEmpty or not sdf_path.IsAbsolutePath():
        raise InputError(f"{stage_label(stage)}: {flag} {path!r} is not an absolute prim path")
    prim = stage.GetPrimAtPath(sdf_path)
    if not prim or not prim.IsValid():
        raise InputError(f"{stage_label(stage)}: {flag} {path} names no prim")
    return prim


def _under(path, roots) -> bool:
    return any(path.HasPrefix(r) for r in roots)


def _damaged(fn):
    """Reading a damaged ``.usdc`` fails lazily, wherever usd-core first unpacks a
    bad value (``Tf.ErrorException`` from a prim's type name, say): a run-level
    error naming the file (the message names the prim or value usd-core reports)."""
    import functools

    @functools.wraps(fn)
    def wrapper(stage, *args, **kwargs):
        try:
            return fn(stage, *args, **kwargs)
        except Tf.ErrorException as exc:
            raise InputError(f"{stage_label(stage)}: usd-core could not read it (a damaged file?): {_first_line(exc)}") from None
        except UnicodeDecodeError as exc:  # a name or token whose bytes are not UTF-8
            raise InputError(f"{stage_label(stage)}: holds a name or token that is not UTF-8 (a damaged file?): {exc}") from None
    return wrapper


@_damaged
def index_stage(stage, selection: Selection, time) -> SceneIndex:
    """Finds the hair, meshes, camera and lights, leaving out what a renderer would."""
    label = stage_label(stage)
    hair_roots = [_prim_at(stage, p, "--hair").GetPath() for p in selection.hair]
    collide_roots = [_prim_at(stage, p, "--collide").GetPath() for p in selection.collide]
    hair, meshes, cameras, lights, left_out = [], [], [], [], []
    settings = []
    # Inactive and unloaded prims are visited only to be listed as left out.
    predicate = Usd.TraverseInstanceProxies(Usd.PrimIsDefined & ~Usd.PrimIsAbstract)
    it = iter(Usd.PrimRange.Stage(stage, predicate))
    for prim in it:
        if not prim.IsActive():
            left_out.append({"prim": str(prim.GetPath()), "reason": "inactive (and all below it)"})
            it.PruneChildren()
            continue
        if not prim.IsLoaded():
            left_out.append({"prim": str(prim.GetPath()), "reason": "payload not loaded (and all below it)"})
            it.PruneChildren()
            continue
        type_name = prim.GetTypeName()
        if prim.IsA(UsdGeom.Imageable):
            img = UsdGeom.Imageable(prim)
            vis = img.GetVisibilityAttr().Get(time)
            if vis == UsdGeom.Tokens.invisible:
                left_out.append({"prim": str(prim.GetPath()), "reason": "invisible (and all below it)"})
                it.PruneChildren()
                continue
            purpose = img.GetPurposeAttr().Get()
            if purpose in (UsdGeom.Tokens.guide, UsdGeom.Tokens.proxy):
                left_out.append({"prim": str(prim.GetPath()), "reason": f"purpose {purpose} (and all below it)"})
                it.PruneChildren()
                continue
        if prim.IsA(UsdGeom.BasisCurves):
            if not hair_roots or _under(prim.GetPath(), hair_roots):
                hair.append(prim)
        elif type_name in _SKIPPED_CURVE_TYPES:
            left_out.append({"prim": str(prim.GetPath()), "reason": f"{type_name} is not read (only BasisCurves are hair)"})
        elif prim.IsA(UsdGeom.Mesh):
            meshes.append((prim, (not collide_roots) or _under(prim.GetPath(), collide_roots)))
        elif prim.IsA(UsdGeom.Camera):
            cameras.append(prim)
        elif prim.HasAPI(UsdLux.LightAPI) or prim.IsA(UsdLux.BoundableLightBase) or prim.IsA(UsdLux.NonboundableLightBase):
            lights.append(prim)
        elif prim.IsA(UsdRender.Settings):
            settings.append(prim)
    for root in hair_roots:
        if not any(p.GetPath().HasPrefix(root) for p in hair):
            raise InputError(f"{label}: --hair {root} selects no visible BasisCurves prim")
    if collide_roots and not any(c for _, c in meshes):
        raise InputError(f"{label}: --collide {', '.join(map(str, collide_roots))} selects no visible Mesh prim")

    render_camera, resolution, resolution_prim = None, None, None
    settings_path = stage.GetMetadata("renderSettingsPrimPath")
    if settings_path:
        settings.sort(key=lambda p: str(p.GetPath()) != settings_path)
    if settings:
        rs = UsdRender.Settings(settings[0])
        rs_path = str(settings[0].GetPath())
        try:
            res = rs.GetResolutionAttr().Get()
            res = None if res is None else (int(res[0]), int(res[1]))
        except (TypeError, ValueError, IndexError, OverflowError):
            res = "unreadable"
        if res is not None and (res == "unreadable" or res[0] <= 0 or res[1] <= 0):
            left_out.append({"prim": rs_path, "reason": f"resolution {res} is not two positive integers: --resolution used"})
        elif res is not None:
            resolution = res
            resolution_prim = rs_path
        targets = rs.GetCameraRel().GetForwardedTargets()
        if targets:
            target = stage.GetPrimAtPath(targets[0])
            if target and target.IsValid():
                render_camera = target
            else:
                left_out.append({"prim": rs_path, "reason": f"camera {targets[0]} names no prim: not used"})

    camera = None
    if selection.camera:
        camera = _prim_at(stage, selection.camera, "--camera")
        if not camera.IsA(UsdGeom.Camera):
            raise InputError(f"{label}: --camera {selection.camera} is a {camera.GetTypeName() or 'typeless prim'}, not a Camera")
    elif len(cameras) == 1:
        camera = cameras[0]
    elif render_camera is not None and render_camera.IsA(UsdGeom.Camera):
        camera = render_camera
    elif len(cameras) > 1:
        left_out.append({"prim": "", "reason": f"{len(cameras)} cameras and no --camera: none used (world-space spacing)"})
    up = str(UsdGeom.GetStageUpAxis(stage))
    return SceneIndex(hair, meshes, camera, lights, resolution, left_out, resolution_prim, up_axis=up)


# ---------------------------------------------------------------- reading


def _get(attr, time):
    """``attr`` at ``time``; at the default time, an attribute that has only time
    samples gives its earliest one (what usdview shows for such a file)."""
    if not attr:
        return None
    value = attr.Get(time)
    if value is None and time.IsDefault() and attr.GetNumTimeSamples() > 0:
        value = attr.Get(Usd.TimeCode.EarliestTime())
    return value


class BadAttribute(Exception):
    """An attribute the reader cannot use: the prim is skipped with a warning
    naming ``attribute`` (or, for the camera, the run stops with an InputError)."""

    def __init__(self, attribute, message):
        super().__init__(message)
        self.attribute = attribute


def error_text(exc) -> str:
    """``str(exc)`` that never fails (usd-core's messages can hold bytes that are not UTF-8)."""
    try:
        text = str(exc)
    except Exception:  # noqa: BLE001  a str() that raises: say what it was
        text = ""
    if not text:
        parts = []
        for a in getattr(exc, "args", ()):
            try:
                parts.append(a.decode("utf-8", "replace") if isinstance(a, bytes) else repr(a))
            except Exception:  # noqa: BLE001  a repr() that raises too (bytes that are not UTF-8)
                continue
        text = " ".join(parts) or f"{type(exc).__name__} (its message is not valid UTF-8)"
    return text.encode("utf-8", "replace").decode("utf-8")


def _world(prim, time):
    """World-from-object as 16 doubles, glam column-major (= USD's row-major).

    Raises :class:`BadAttribute` (``xformOpOrder``) where usd-core refuses the
    prim's or an ancestor's transform ops (an unknown op, an op of the wrong type)."""
    try:
        m = UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(time)
    except Exception as exc:  # pxr raises Tf.ErrorException
        raise BadAttribute("xformOpOrder", f"transform not computable: {_first_line(exc)}") from None
    return np.array(m, dtype=np.float64).reshape(16)


# numpy kinds accepted per expected dtype: floats read as floats (any precision),
# integers as integers (any width; range-checked below).
_KINDS = {np.dtype(np.float32): "fiu", np.dtype(np.float64): "fiu", np.dtype(np.int32): "iu", np.dtype(np.int64): "iu"}


def _vt(value, dtype, shape_tail=(), what="value", type_name=None):
    """A Vt array as a contiguous numpy array of ``dtype`` and shape ``(n,) + shape_tail``.

    Raises :class:`BadAttribute` when the value is of another shape or kind (an
    attribute authored with the wrong type, e.g. ``points`` as ``float2[]``) or an
    integer out of ``dtype``'s range."""
    if value is None:
        return None
    dtype = np.dtype(dtype)
    try:
        arr = np.asarray(value)
    except Exception:  # noqa: BLE001  a pxr value numpy cannot read
        arr = None
    shown = _value_type_name(value) or type_name or type(value).__name__
    expected = f"{'a ' + str(shape_tail[0]) + '-vector' if shape_tail else 'a number'} array"
    if arr is None or arr.dtype.kind not in _KINDS[dtype] or arr.ndim != 1 + len(shape_tail) or tuple(arr.shape[1:]) != tuple(shape_tail):
        if arr is not None and arr.size == 0 and arr.dtype.kind in _KINDS[dtype]:
            return np.zeros((0,) + tuple(shape_tail), dtype=dtype)
        raise BadAttribute(what, f"is {shown}, expected {expected}")
    if dtype.kind == "i" and arr.size:
        info = np.iinfo(dtype)
        lo, hi = int(arr.min()), int(arr.max())
        if lo < info.min or hi > info.max:
            raise BadAttribute(what, f"holds {lo if lo < info.min else hi}, out of the range of {dtype.name}")
    # A view of the Vt array's own buffer (read-only) when it already has the dtype:
    # one conversion at most, no copy of a points array of millions of CVs.
    return np.ascontiguousarray(arr.astype(dtype, copy=False))


def _value_type_name(value):
    """The USD type of a value as authored (``float2[]``), whatever the schema declares."""
    try:
        name = Sdf.GetValueTypeNameForValue(value)
    except Exception:  # noqa: BLE001
        return None
    return str(name) if name else None


# The core computes in f32 and squares lengths (areas, squared distances): a
# world-space coordinate or width beyond this (scene units) would overflow them.
MAX_WORLD_LENGTH = 1e15


def _world_checked(prim, time, points, widths=None, counts=None):
    """:func:`_world`, and :class:`BadAttribute` when the prim's finite points or
    widths reach beyond :data:`MAX_WORLD_LENGTH` in world space.

    With ``counts`` (curves), only the CVs of curves whose CVs are all finite
    count, as for the local origin: validation drops the others whatever they hold."""
    m = _world(prim, time)
    if _certainly_within(points, m) and (widths is None or _widths_certainly_within(widths, m)):
        return m
    usable = np.all(np.isfinite(points), axis=1) if len(points) else np.zeros(0, bool)
    if counts is not None and len(points):
        n = np.maximum(counts.astype(np.int64), 0)
        if int(n.sum()) != len(points):
            usable = np.zeros(len(points), bool)  # the core skips the prim (counts do not add up)
        else:
            starts = np.minimum(np.concatenate([[0], np.cumsum(n)[:-1]]), len(points) - 1)  # empty curves: overridden below
            curve_ok = np.logical_and.reduceat(usable, starts) if len(n) else np.zeros(0, bool)
            curve_ok = np.where(n > 0, curve_ok, False)
            usable = np.repeat(curve_ok, n)
    if usable.any():
        mat = m.reshape(4, 4)
        with np.errstate(all="ignore"):
            p = points[usable].astype(np.float64) @ mat[:3, :3] + mat[3, :3]
            big = np.abs(p)
        if big.size and not (np.nanmax(big) <= MAX_WORLD_LENGTH):
            raise BadAttribute("xformOpOrder", f"puts points {float(np.nanmax(big)):.3g} from the origin in world space, beyond "
                               f"{MAX_WORLD_LENGTH:g} scene units (the core's f32 areas would overflow)")
    if widths is not None and len(widths):
        with np.errstate(all="ignore"):
            scale = abs(float(np.linalg.det(m.reshape(4, 4)[:3, :3]))) ** (1.0 / 3.0)
            w = np.abs(widths[np.isfinite(widths)]).astype(np.float64) * scale
        if w.size and not (w.max() <= MAX_WORLD_LENGTH):
            raise BadAttribute("widths", f"reach {w.max():.3g} in world space, beyond {MAX_WORLD_LENGTH:g} scene units")
    return m


def _certainly_within(points, m):
    """True when no point can land beyond :data:`MAX_WORLD_LENGTH` in world space,
    from a bound on all of them at once (the largest coordinate, the matrix's
    column sums), without transforming each: the common case, checked in two
    passes over the array. False (a NaN or infinite CV, or a bound too large):
    :func:`_world_checked` transforms the usable points one by one."""
    if not len(points):
        return True
    with np.errstate(all="ignore"):
        r = max(abs(float(np.max(points))), abs(float(np.min(points))))  # NaN when any is NaN
        mat = m.reshape(4, 4)
        bound = r * float(np.abs(mat[:3, :3]).sum(axis=0).max()) + float(np.abs(mat[3, :3]).max())
    return bool(bound * (1.0 + 1e-9) <= MAX_WORLD_LENGTH)


def _widths_certainly_within(widths, m):
    """As :func:`_certainly_within`, for widths (all finite and small enough)."""
    if not len(widths):
        return True
    with np.errstate(all="ignore"):
        r = max(abs(float(np.max(widths))), abs(float(np.min(widths))))
        scale = abs(float(np.linalg.det(m.reshape(4, 4)[:3, :3]))) ** (1.0 / 3.0)
    return bool(r * scale * (1.0 + 1e-9) <= MAX_WORLD_LENGTH)


def _read(attr, time, dtype, shape_tail=()):
    """``attr`` at ``time`` (:func:`_get`) as :func:`_vt`; ``None`` when it has no value."""
    try:
        value = _get(attr, time)
    except Exception as exc:  # noqa: BLE001  pxr could not read the value
        raise BadAttribute(attr.GetName(), f"unreadable: {_first_line(exc)}") from None
    return _vt(value, dtype, shape_tail, attr.GetName(), str(attr.GetTypeName()))


def _primvar(prim, name, time, dtype, shape_tail=()):
    pv = UsdGeom.PrimvarsAPI(prim).GetPrimvar(name)
    if not pv or not pv.HasAuthoredValue():
        return None
    try:
        value = pv.ComputeFlattened(time)
        if value is None and time.IsDefault():
            value = pv.ComputeFlattened(Usd.TimeCode.EarliestTime())
    except Exception as exc:  # noqa: BLE001  e.g. indices of the wrong type
        raise BadAttribute(f"primvars:{name}", f"unreadable: {_first_line(exc)}") from None
    if value is None:
        return None
    return {"values": _vt(value, dtype, shape_tail, f"primvars:{name}", str(pv.GetTypeName())),
            "interpolation": str(pv.GetInterpolation()), "authored_interpolation": pv.HasAuthoredInterpolation()}


def _curve_ids(prim, time):
    api = UsdGeom.PrimvarsAPI(prim)
    for name in CURVE_ID_PRIMVARS:
        pv = api.GetPrimvar(name)
        if pv and pv.HasAuthoredValue() and pv.GetInterpolation() == UsdGeom.Tokens.uniform:
            type_name = pv.GetTypeName().scalarType
            if type_name not in (Sdf.ValueTypeNames.Int, Sdf.ValueTypeNames.Int64, Sdf.ValueTypeNames.UInt, Sdf.ValueTypeNames.UInt64):
                continue
            try:
                value = pv.ComputeFlattened(time)
            except Exception as exc:  # noqa: BLE001
                raise BadAttribute(f"primvars:{name}", f"unreadable: {_first_line(exc)}") from None
            if value is not None:
                ids = np.asarray(value)
                if ids.dtype.kind == "u" and ids.size and int(ids.max()) > np.iinfo(np.int64).max:
                    raise BadAttribute(f"primvars:{name}", f"holds {int(ids.max())}, beyond int64")
                return _vt(value, np.int64, (), f"primvars:{name}", str(pv.GetTypeName())), f"primvars:{name}"
    return None, None


def read_curves(prim, time, label):
    """One BasisCurves prim as a dict, or ``(None, reason)`` when it cannot be read."""
    curves = UsdGeom.BasisCurves(prim)
    path = str(prim.GetPath())
    ctype = _get(curves.GetTypeAttr(), time)
    basis = _get(curves.GetBasisAttr(), time)
    wrap = _get(curves.GetWrapAttr(), time)
    if ctype not in _CURVE_TYPES:
        return None, f"{label}: {path}.type = {ctype!r} is not linear or cubic"
    if ctype == "cubic" and basis not in _CURVE_BASES:
        return None, f"{label}: {path}.basis = {basis!r} is not bezier, bspline or catmullRom"
    if wrap not in _CURVE_WRAPS:
        return None, f"{label}: {path}.wrap = {wrap!r} is not nonperiodic, periodic or pinned"
    try:
        return _read_curves(prim, curves, path, ctype, basis, wrap, time, label), None
    except BadAttribute as exc:
        return None, f"{label}: {path}.{exc.attribute} {exc}"


def _read_curves(prim, curves, path, ctype, basis, wrap, time, label):
    points = _read(curves.GetPointsAttr(), time, np.float32, (3,))
    counts = _read(curves.GetCurveVertexCountsAttr(), time, np.int32)
    if points is None:
        points = np.zeros((0, 3), np.float32)
    if counts is None:
        counts = np.zeros(0, np.int32)
    widths = None
    wattr = curves.GetWidthsAttr()
    if wattr.HasAuthoredValue():
        wvalue = _read(wattr, time, np.float32)
        if wvalue is not None and len(wvalue) > 0:
            interp = curves.GetWidthsInterpolation()
            authored = wattr.GetMetadata("interpolation") is not None
            if len(wvalue) == 1 and not authored:
                interp = "constant"  # one value, no interpolation authored: constant
            if str(interp) not in _INTERPOLATIONS:
                raise BadAttribute("widths", f"interpolation = {str(interp)!r} is not one of {', '.join(_INTERPOLATIONS)}")
            widths = {"values": wvalue, "interpolation": str(interp)}
    # As for meshes: the bound material's constant diffuseColor (what a
    # renderer shades with), else displayColor (also when diffuseColor is
    # connected, to a primvar reader say).
    color = _material_diffuse(prim, time) or _primvar(prim, "displayColor", time, np.float32, (3,))
    if color is not None and len(color["values"]) == 1 and not color.get("authored_interpolation", True):
        color["interpolation"] = "constant"
    if color is not None and color["interpolation"] not in _INTERPOLATIONS:
        raise BadAttribute("primvars:displayColor", f"interpolation = {color['interpolation']!r} is not one of {', '.join(_INTERPOLATIONS)}")
    ids, id_attr = _curve_ids(prim, time)
    return {
        "name": path,
        "type": str(ctype),
        # The basis means nothing to linear curves (whatever token it holds).
        "basis": str(basis) if (ctype == "cubic" and basis) else "bezier",
        "wrap": str(wrap),
        "curve_vertex_counts": counts,
        "points": points,
        "world_from_object": _world_checked(prim, time, points, None if widths is None else widths["values"], counts),
        "widths": widths,
        "display_color": color,
        "curve_ids": ids,
        "curve_id_attribute": id_attr,
    }


def _material_diffuse(prim, time):
    try:
        material, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()
    except Exception:
        return None
    if not material:
        return None
    try:
        shader = material.ComputeSurfaceSource()[0]
        if not shader:
            return None
        inp = shader.GetInput("diffuseColor")
        if not inp or inp.HasConnectedSource():
            return None  # a texture: not read; fall back to displayColor
    except Exception:  # noqa: BLE001  pxr: a connection that is not a path list-op, say
        return None
    try:
        value = np.asarray(inp.Get(time), dtype=np.float64)
    except Exception:  # noqa: BLE001  diffuseColor of another type: not a colour
        return None
    if value.shape != (3,):
        return None
    return {"values": value.astype(np.float32).reshape(1, 3), "interpolation": "constant"}


def read_mesh(prim, collide, time):
    """One Mesh prim as a dict; raises :class:`BadAttribute` when it cannot be read."""
    mesh = UsdGeom.Mesh(prim)
    albedo = _material_diffuse(prim, time) or _primvar(prim, "displayColor", time, np.float32, (3,))
    if albedo is not None:
        albedo = {"values": albedo["values"], "interpolation": albedo["interpolation"]}
        if albedo["interpolation"] not in _INTERPOLATIONS:
            albedo = None  # the core's default albedo; an unknown token means nothing
    empty = lambda tail=(): np.zeros((0,) + tail, np.float32 if tail else np.int32)  # noqa: E731
    points = _read(mesh.GetPointsAttr(), time, np.float32, (3,))
    counts = _read(mesh.GetFaceVertexCountsAttr(), time, np.int32)
    indices = _read(mesh.GetFaceVertexIndicesAttr(), time, np.int32)
    holes = _read(mesh.GetHoleIndicesAttr(), time, np.int32)
    return {
        "subdivision": _subdivision_scheme(mesh),
        "name": str(prim.GetPath()),
        "points": empty((3,)) if points is None else points,
        "face_vertex_counts": empty() if counts is None else counts,
        "face_vertex_indices": empty() if indices is None else indices,
        "hole_indices": empty() if holes is None else holes,
        "world_from_object": _world_checked(prim, time, empty((3,)) if points is None else points),
        "albedo": albedo,
        "collide": bool(collide),
    }


def _subdivision_scheme(mesh):
    """``(scheme, authored)`` of a Mesh; USD's fallback is catmullClark."""
    attr = mesh.GetSubdivisionSchemeAttr()
    try:
        scheme = attr.Get()
    except Exception:  # noqa: BLE001  a value of another type: the fallback
        scheme = None
    authored = bool(attr and attr.HasAuthoredValue())
    return (str(scheme) if scheme else "catmullClark"), authored


def _conform_window(frustum, aspect):
    """Widens the frustum window to the image aspect (CameraUtil's 'fit')."""
    window = frustum.GetWindow()
    lo, hi = window.GetMin(), window.GetMax()
    w, h = hi[0] - lo[0], hi[1] - lo[1]
    if w <= 0 or h <= 0:
        return
    cx, cy = (lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2
    if w / h < aspect:
        w = h * aspect
    else:
        h = w / aspect
    frustum.SetWindow(Gf.Range2d(Gf.Vec2d(cx - w / 2, cy - h / 2), Gf.Vec2d(cx + w / 2, cy + h / 2)))


def read_camera(prim, time, resolution, label=""):
    """The camera's projection. The camera sets the point density of the plan, so a
    camera that cannot be used stops the run (InputError naming prim and attribute)."""
    path = str(prim.GetPath())
    try:
        _world(prim, time)
        cam = UsdGeom.Camera(prim).GetCamera(time)
        frustum = cam.frustum
        _conform_window(frustum, resolution[0] / resolution[1])
        clip_from_world = np.array(frustum.ComputeViewMatrix() * frustum.ComputeProjectionMatrix(), dtype=np.float64).reshape(16)
    except BadAttribute as exc:
        raise InputError(f"{label}: camera {path}.{exc.attribute} {exc}; fix it or choose another with --camera") from None
    except Exception as exc:  # noqa: BLE001  pxr refused an attribute of the camera
        raise InputError(f"{label}: camera {path}: {_first_line(exc)}; fix it or choose another with --camera") from None
    if not np.all(np.isfinite(clip_from_world)) or cam.focalLength <= 0 or not math.isfinite(cam.focalLength) \
            or not (cam.horizontalAperture > 0 and cam.verticalAperture > 0):
        raise InputError(f"{label}: camera {path}: no usable projection at {_time_value(time)} (focalLength "
                         f"{cam.focalLength:g}, horizontalAperture {cam.horizontalAperture:g}, verticalAperture "
                         f"{cam.verticalAperture:g}, or its transform is not finite); fix it or choose another with --camera")
    return {
        "name": path,
        "clip_from_world": clip_from_world,
        "resolution": [int(resolution[0]), int(resolution[1])],
    }


def _light_input(light, name, default, time):
    attr = light.GetPrim().GetAttribute(f"inputs:{name}")
    if attr and attr.HasAuthoredValue():
        value = attr.Get(time)
        if value is not None:
            return value
    attr = light.GetPrim().GetAttribute(name)  # pre-connectable-API files
    if attr and attr.HasAuthoredValue():
        value = attr.Get(time)
        if value is not None:
            return value
    return default


# Brighter than this (linear radiance, any channel) is a typo, not a light: its
# bounce would overflow the f32 sums of the GI.
MAX_LIGHT_RADIANCE = 1e12


def _light_number(light, name, default, time, lo=-math.inf):
    value = _light_input(light, name, default, time)
    try:
        x = float(value)
    except (TypeError, ValueError, OverflowError):
        raise BadAttribute(f"inputs:{name}", f"is {type(value).__name__} {value!r:.60}, expected a number") from None
    if not (math.isfinite(x) and x >= lo):
        raise BadAttribute(f"inputs:{name}", f"= {x!r} is not a finite number{'' if lo == -math.inf else f' >= {lo:g}'}")
    return x


def read_light(prim, time, warnings, index=None):
    """One UsdLux light as a dict, or None (with a warning) when unsupported or unusable.
    ``index`` (the run's SceneIndex) gives the stage's up axis, ``--dome-pole`` and the
    texture cache; without it the dome textures are read anew."""
    path = str(prim.GetPath())
    try:
        return _read_light(prim, path, time, warnings, index)
    except BadAttribute as exc:
        warnings.append({"prim": path, "attribute": exc.attribute, "message": f"{path}.{exc.attribute} {exc}; light ignored"})
        return None


def _read_light(prim, path, time, warnings, index=None):
    light = UsdLux.LightAPI(prim)
    color = _light_input(light, "color", Gf.Vec3f(1, 1, 1), time)
    try:
        color = np.asarray(color, dtype=np.float64)
    except (TypeError, ValueError):
        color = None
    if color is None or color.shape != (3,) or not np.all(np.isfinite(color)) or np.any(color < 0):
        raise BadAttribute("inputs:color", "is not three finite numbers >= 0")
    intensity = _light_number(light, "intensity", 1.0, time, lo=0.0)
    exposure = _light_number(light, "exposure", 0.0, time)
    scale = intensity * 2.0 ** min(exposure, 1000.0)  # 2^1024 overflows a double
    radiance = [float(c) * scale for c in color]
    if not all(math.isfinite(c) and c <= MAX_LIGHT_RADIANCE for c in radiance):
        culprit = "inputs:intensity" if max(color) * intensity > MAX_LIGHT_RADIANCE else "inputs:exposure"
        raise BadAttribute(culprit, f"gives color × intensity × 2^exposure = {max(radiance):.3g}, above {MAX_LIGHT_RADIANCE:g}")
    world = _world(prim, time).reshape(4, 4)
    if not np.all(np.isfinite(world)):
        raise BadAttribute("xformOpOrder", "transform is not finite")
    if prim.IsA(UsdLux.DistantLight):
        # Lights emit along their local -Z.
        d = -world[2, :3]
        d = d / (np.linalg.norm(d) or 1.0)
        return {"name": path, "kind": "distant", "color": radiance, "direction": d.tolist(),
                "angle": _light_number(light, "angle", 0.53, time, lo=0.0)}
    if prim.IsA(UsdLux.SphereLight):
        return {"name": path, "kind": "sphere", "color": radiance, "position": world[3, :3].tolist(),
                "radius": _light_number(light, "radius", 0.5, time, lo=0.0)}
    if prim.IsA(UsdLux.DomeLight) or _is_dome_1(prim):
        tex = _light_input(light, "texture:file", None, time)
        tex_path = None
        if tex is not None and not isinstance(tex, Sdf.AssetPath):
            raise BadAttribute("inputs:texture:file", f"is {type(tex).__name__}, expected an asset path")
        if tex is not None:
            tex_path = tex.resolvedPath or tex.path or None
            if tex_path and not os.path.isabs(tex_path):
                tex_path = os.path.join(os.path.dirname(prim.GetStage().GetRootLayer().realPath or "."), tex_path)
        texture = _dome_texture(light, path, tex_path, time, warnings, index) if tex_path else None
        rot = _dome_pole(prim, path, world[:3, :3], warnings, index) @ world[:3, :3]
        return {"name": path, "kind": "dome", "color": radiance, "texture": texture,
                "local_from_dome": np.ascontiguousarray(rot, dtype=np.float64).reshape(9).tolist()}
    warnings.append({"prim": path, "message": f"{prim.GetTypeName()} is not supported for colour bleeding; light ignored"})
    return None


#: Turns the dome's own frame (OpenEXR's lat-long: +Y the top pole, longitude 0
#: along +Z) so that its top pole is +Z and longitude 0 is -Y, as UsdLuxDomeLight_1
#: defines poleAxis "Z" (a rotation of +90 degrees about X; USD's row-vector
#: convention: the rows are the images of the dome's axes).
POLE_Z = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
_POLE_AXES = ("scene", "Y", "Z")
_TEXTURE_FORMATS = ("automatic", "latlong")


def _is_dome_1(prim):
    dome_1 = getattr(UsdLux, "DomeLight_1", None)
    return prim.GetTypeName() == "DomeLight_1" or (dome_1 is not None and prim.IsA(dome_1))


def _rotation_free(m3):
    """Whether a 3x3 transform has no rotation (scale aside)."""
    norms = np.linalg.norm(m3, axis=1)
    if not np.all(norms > 0):
        return False
    return bool(np.allclose(m3 / norms[:, None], np.eye(3), atol=1e-6))


def _dome_pole(prim, path, m3, warnings, index):
    """The pole alignment of a dome (applied before its transform, to the dome alone):
    identity for a +Y pole, ``POLE_Z`` for +Z."""
    up = index.up_axis if index is not None else str(UsdGeom.GetStageUpAxis(prim.GetStage()))
    if _is_dome_1(prim):
        # UsdLuxDomeLight_1: poleAxis "scene" (fallback) follows the stage's up axis.
        attr = prim.GetAttribute("poleAxis")
        pole = attr.Get() if attr else None
        pole = "scene" if pole is None else str(pole)
        if pole not in _POLE_AXES:
            warnings.append({"prim": path, "attribute": "poleAxis", "once": ("poleAxis", path),
                             "message": f"{path}.poleAxis = {pole!r} is not scene, Y or Z; scene used (the stage's up axis, {up})"})
            pole = "scene"
        axis = up if pole == "scene" else pole
        return POLE_Z if axis == "Z" else np.eye(3)
    # A plain DomeLight's pole is +Y whatever the stage's up axis (UsdLux), unless --dome-pole says.
    chosen = index.dome_pole if index is not None else None
    if chosen is None and up == "Z" and _rotation_free(m3):
        warnings.append({"prim": path, "once": ("dome pole", path),
                         "message": f"{path}: a DomeLight (not DomeLight_1) in a Z-up stage without a rotation: its top pole "
                                    "is +Y, as UsdLux defines it, so its sky lies on its side here (an exporter that writes "
                                    "no rotation, as Blender 5.0, means +Z); --dome-pole z takes +Z, --dome-pole y keeps +Y "
                                    "and this warning away, or rotate the light or make it a DomeLight_1 (poleAxis)"})
    return POLE_Z if chosen == "z" else np.eye(3)


def _dome_texture(light, path, tex_path, time, warnings, index):
    """The dome's texels, float32 (H, W, 3), or None with a warning: the light is kept
    without its texture (its colour alone, from every direction)."""
    fmt = _light_input(light, "texture:format", "automatic", time)
    if str(fmt) not in _TEXTURE_FORMATS:
        warnings.append({"prim": path, "attribute": "inputs:texture:format", "once": ("texture format", path, str(fmt)),
                         "message": f"{path}.inputs:texture:format = {str(fmt)!r}: only latlong maps are read; the light is "
                                    "kept without its texture (its colour from every direction)"})
        return None
    cache = index.textures if index is not None else {}
    if tex_path not in cache:
        from . import _core

        try:
            cache[tex_path] = _core.read_env_texture(tex_path)
        except ValueError as exc:
            cache[tex_path] = str(exc)
    texture = cache[tex_path]
    if isinstance(texture, str):
        from . import _core

        warnings.append({"prim": path, "attribute": "inputs:texture:file", "once": ("texture", path, tex_path),
                         "message": f"{path}.inputs:texture:file cannot be read: {texture} (hairgi reads "
                                    f"{_core.env_texture_formats()}); the light is kept without its texture (its colour "
                                    "from every direction)"})
        return None
    return texture


@_damaged
def read_frame(stage, index: SceneIndex, time, default_resolution, warnings):
    """The scene at one time code, as the dict ``_core`` reads."""
    label = stage_label(stage)
    hair = []
    for prim in index.hair:
        data, err = read_curves(prim, time, label)
        if data is None:
            path = str(prim.GetPath())
            attribute = err.split(f"{path}.", 1)[1].split(" ", 1)[0] if f"{path}." in err else None
            warnings.append({"prim": path, "attribute": attribute, "message": err + "; prim skipped"})
            continue
        if data["widths"] is None:
            path = data["name"]
            width = "" if index.default_width is None else f"{index.default_width:g} scene units, "
            warnings.append({"prim": path, "attribute": "widths", "once": ("widths", path),
                             "message": f"{path} has no widths (particle hair, say): every curve is the default width "
                                        f"thick ({width}bake.default_width; 0.1 mm by default, converted with the stage's "
                                        "metersPerUnit); author widths for the occlusion of the real hair"})
        hair.append(data)
    meshes = []
    for prim, collide in index.meshes:
        try:
            mesh = read_mesh(prim, collide, time)
        except BadAttribute as exc:
            path = str(prim.GetPath())
            warnings.append({"prim": path, "attribute": exc.attribute,
                             "message": f"{label}: {path}.{exc.attribute} {exc}; mesh skipped (neither fades nor occludes)"})
            continue
        scheme, authored = mesh.pop("subdivision")
        if scheme not in ("none", "bilinear"):  # bilinear: the limit surface is the cage's
            path = mesh["name"]
            why = "authored" if authored else "USD's fallback: not authored"
            warnings.append({"prim": path, "attribute": "subdivisionScheme", "once": ("subdivision", path),
                             "message": f"{path}.subdivisionScheme is {scheme} ({why}): a renderer draws its smooth limit "
                                        "surface, hairgi bakes the control cage (its faces as they are); author "
                                        "subdivisionScheme = \"none\" if the cage is the surface, or subdivide the mesh before the bake"})
        meshes.append(mesh)
    resolution = index.resolution or default_resolution
    camera = read_camera(index.camera, time, resolution, label) if index.camera is not None else None
    lights = []
    for prim in index.lights:
        light = read_light(prim, time, warnings, index)
        if light is not None:
            lights.append(light)
    return {"time": _time_value(time), "hair": hair, "meshes": meshes, "camera": camera, "lights": lights}


def _time_value(time):
    return None if time.IsDefault() else float(time.GetValue())


# More frames than this in the stage's own range is a typo in its metadata, not
# a shot (10,000 frames is 7 minutes at 24 fps): the run asks for --frames.
MAX_STAGE_FRAMES = 10_000
# More frames than this in --frames is refused before any list is built.
MAX_FRAMES = 1_000_000


def frame_times(stage, frames: str | None):
    """The time codes to compute: ``--frames`` or the stage's authored range."""
    if frames:
        return [Usd.TimeCode(t) for t in parse_frames(frames)]
    if stage.HasAuthoredTimeCodeRange():
        start, end = stage.GetStartTimeCode(), stage.GetEndTimeCode()
        label = stage_label(stage)
        if not (math.isfinite(start) and math.isfinite(end)):
            raise InputError(f"{label}: layer metadata startTimeCode {start} / endTimeCode {end} is not finite")
        if end < start:
            raise InputError(f"{label}: endTimeCode {end} is before startTimeCode {start}")
        n = int(math.floor(end - start + 1e-9)) + 1
        if n > MAX_STAGE_FRAMES:
            raise InputError(f"{label}: layer metadata startTimeCode {start:g} .. endTimeCode {end:g} is {n} frames, more than "
                             f"{MAX_STAGE_FRAMES}: give the frames to bake with --frames")
        return [Usd.TimeCode(start + i) for i in range(n)]
    return [Usd.TimeCode.Default()]


def parse_frames(text: str):
    """``A:B[:step]`` (inclusive) or ``f1,f2,...``."""
    text = text.strip()
    try:
        if ":" in text:
            parts = [float(x) for x in text.split(":")]
            if len(parts) not in (2, 3):
                raise ValueError
            a, b = parts[0], parts[1]
            step = parts[2] if len(parts) == 3 else 1.0
            if step <= 0 or b < a or not all(math.isfinite(x) for x in parts):
                raise ValueError
            n = int(math.floor((b - a) / step + 1e-9)) + 1
            if n > MAX_FRAMES:
                raise InputError(f"--frames {text!r}: {n} frames, more than {MAX_FRAMES}")
            return [a + i * step for i in range(n)]
        values = [float(x) for x in text.split(",") if x.strip()]
        if not values or not all(math.isfinite(x) for x in values):
            raise ValueError
        return sorted(set(values))
    except ValueError:
        raise InputError(f"--frames {text!r}: expected A:B[:step] with A <= B and step > 0, or a list f1,f2,...") from None


def time_code(value):
    return Usd.TimeCode(float(value))


def reference_time(stage, times):
    """The frame at which sample positions are fixed: the shot's first frame.

    The stage's startTimeCode when authored (so that farm chunks of one shot
    agree), else the first frame computed.
    """
    if stage.HasAuthoredTimeCodeRange():
        return Usd.TimeCode(stage.GetStartTimeCode())
    return times[0]


# ---------------------------------------------------------------- writing


def _rel_path(target, start_dir):
    try:
        return os.path.relpath(target, start_dir)
    except ValueError:
        return target


class OutputLayer:
    """The output layer, built in memory and saved atomically at the end."""

    def __init__(self, stage, out_path, input_path):
        self.out_path = out_path
        self.layer = Sdf.Layer.CreateAnonymous(".usda")
        self.source = stage  # the input, read only (write_hair_cvs asks it about instancing)
        self.stage = Usd.Stage.Open(self.layer)
        # The input is sublayered only when the layer is finished (`finish`):
        # authoring then does not compose, or re-compose, the whole scene.
        self.input_path = input_path
        for key in ("framesPerSecond", "timeCodesPerSecond"):
            value = stage.GetMetadata(key) if stage.HasAuthoredMetadata(key) else 1.0
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                # usd-core writes it but cannot read it back: the output would not open.
                raise InputError(f"{stage_label(stage)}: layer metadata {key} = {value!r} is not a positive number")
        for key in ("framesPerSecond", "timeCodesPerSecond", "startTimeCode", "endTimeCode"):
            if stage.HasAuthoredMetadata(key):
                self.stage.SetMetadata(key, stage.GetMetadata(key))
        # Always authored, so that the output says what it was computed in.
        up, meters = UsdGeom.GetStageUpAxis(stage), UsdGeom.GetStageMetersPerUnit(stage)
        label = stage_label(stage)
        if up not in (UsdGeom.Tokens.y, UsdGeom.Tokens.z):
            raise InputError(f"{label}: layer metadata upAxis = {str(up)!r} is not Y or Z")
        if not (isinstance(meters, (int, float)) and math.isfinite(meters) and meters > 0):
            raise InputError(f"{label}: layer metadata metersPerUnit = {meters!r} is not a positive number")
        UsdGeom.SetStageUpAxis(self.stage, up)
        UsdGeom.SetStageMetersPerUnit(self.stage, meters)
        UsdGeom.Scope.Define(self.stage, "/HairGI")
        # The composed stage takes its default prim from the root layer: keep the input's.
        default_prim = stage.GetDefaultPrim()
        self.layer.defaultPrim = default_prim.GetName() if default_prim else "HairGI"
        self.points = {}

    def _points_prim(self, hair_path):
        prim_path = Sdf.Path("/HairGI").AppendPath(Sdf.Path(hair_path).MakeRelativePath(Sdf.Path.absoluteRootPath))
        if prim_path not in self.points:
            for ancestor in prim_path.GetParentPath().GetPrefixes():
                if not self.stage.GetPrimAtPath(ancestor):
                    UsdGeom.Scope.Define(self.stage, ancestor)
            pts = UsdGeom.Points.Define(self.stage, prim_path)
            self.points[prim_path] = pts
        return self.points[prim_path]

    def write_hair(self, hair_path, time, rows, run_info):
        """One hair prim's points at one time. ``rows``: dict of numpy arrays."""
        pts = self._points_prim(hair_path)
        tc = time
        p = rows["p"]
        pts.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(p), tc)
        pts.GetWidthsAttr().Set(Vt.FloatArray.FromNumpy(rows["width"]), tc)
        pts.SetWidthsInterpolation(UsdGeom.Tokens.vertex)
        if len(p):
            half = float(rows["width"].max()) * 0.5
            lo, hi = p.min(axis=0) - half, p.max(axis=0) + half
            extent = Vt.Vec3fArray([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))])
        else:
            extent = Vt.Vec3fArray(0)
        pts.GetExtentAttr().Set(extent, tc)
        # A stable id per baked sample (its number in the plan): the same id
        # names the same (curve, u) on every frame and in every farm chunk.
        pts.GetIdsAttr().Set(Vt.Int64Array.FromNumpy(np.ascontiguousarray(rows["id"], dtype=np.int64)), tc)
        api = UsdGeom.PrimvarsAPI(pts)
        _set_primvar(api, "hairgi:curveIndex", Sdf.ValueTypeNames.IntArray, Vt.IntArray.FromNumpy(rows["curve"].astype(np.int32)), tc)
        _set_primvar(api, "hairgi:u", Sdf.ValueTypeNames.FloatArray, Vt.FloatArray.FromNumpy(rows["u"]), tc)
        _set_primvar(api, "hairgi:area", Sdf.ValueTypeNames.FloatArray, Vt.FloatArray.FromNumpy(rows["area"]), tc)
        if rows.get("normal") is not None:
            pts.GetNormalsAttr().Set(Vt.Vec3fArray.FromNumpy(rows["normal"]), tc)
            pts.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
        if rows.get("tangent") is not None:
            _set_primvar(api, "hairgi:tangent", Sdf.ValueTypeNames.Vector3fArray, Vt.Vec3fArray.FromNumpy(rows["tangent"]), tc)
        if rows.get("fade") is not None:
            _set_primvar(api, "hairgi:fade", Sdf.ValueTypeNames.FloatArray, Vt.FloatArray.FromNumpy(rows["fade"]), tc)
        if rows.get("ao") is not None:
            ao = rows["ao"]
            _set_primvar(api, "ao", Sdf.ValueTypeNames.FloatArray, Vt.FloatArray.FromNumpy(ao), tc)
            shown = np.repeat((1.0 - ao).reshape(-1, 1), 3, axis=1).astype(np.float32)
        else:
            shown = rows["color"]
        _set_primvar(api, "displayColor", Sdf.ValueTypeNames.Color3fArray, Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(shown)), tc)
        if rows.get("indirect") is not None:
            _set_primvar(api, "indirect", Sdf.ValueTypeNames.Color3fArray, Vt.Vec3fArray.FromNumpy(rows["indirect"]), tc)
        if rows.get("environment") is not None:
            _set_primvar(api, "hairgi:environment", Sdf.ValueTypeNames.Color3fArray, Vt.Vec3fArray.FromNumpy(rows["environment"]), tc)
        if rows.get("bent_normal") is not None:
            _set_primvar(api, "hairgi:bentNormal", Sdf.ValueTypeNames.Normal3fArray, Vt.Vec3fArray.FromNumpy(rows["bent_normal"]), tc)
        prim = pts.GetPrim()
        schema.apply_points_api(prim)  # after the primvars: see schema.apply_points_api
        prim.SetCustomDataByKey("hairgi:source", hair_path)
        for key, value in run_info.items():
            prim.SetCustomDataByKey(f"hairgi:{key}", value)

    def write_mesh(self, mesh_path, time, ao, indirect, environment=None):
        """An ``over`` of a receiving mesh with per-vertex ``ao``, ``indirect``
        and (with a DomeLight) ``hairgi:environment``.

        Returns ``None`` when written (or nothing to write), else why not: a
        mesh inside an instance (an instance proxy) cannot take an over."""
        if ao is None and indirect is None:
            return None  # nothing received (GI did not run): no empty over
        prim = self._override(mesh_path)
        if prim is None:
            return (f"{mesh_path}: inside an instance (an instance proxy), where an over cannot reach; "
                    "it occluded and received in the GI, but its per-vertex ao / indirect are not written")
        api = UsdGeom.PrimvarsAPI(prim)
        _set_results(api, ao, indirect, time)
        if environment is not None:
            _set_primvar(api, "hairgi:environment", Sdf.ValueTypeNames.Color3fArray, Vt.Vec3fArray.FromNumpy(environment), time)
        schema.apply_mesh_api(prim)
        return None

    def write_hair_cvs(self, hair_path, time, ao, indirect=None):
        """An ``over`` of a hair ``BasisCurves`` prim at its input path with
        ``primvars:ao`` (float[]) and ``primvars:indirect`` (color3f[], only
        when given), one value per CV (vertex interpolation): the transfer
        stage's values, for shaders that read primvars rather than the cloud.

        Returns ``None`` when written (or nothing to write), else why not: a
        hair prim inside an instance (an instance proxy) cannot take an over;
        USD composes a prototype's descendants from the prototype alone."""
        if ao is None:
            return None  # the transfer stage did not run: no empty over
        prim = self._override(hair_path)
        if prim is None:
            return (f"{hair_path}: inside an instance (an instance proxy), where an over cannot reach; "
                    "its CVs get no primvars:ao / primvars:indirect (its /HairGI points have the results)")
        _set_results(UsdGeom.PrimvarsAPI(prim), ao, indirect, time)
        return None

    def _override(self, path):
        """An ``over`` of the input prim at ``path``, or ``None`` where one cannot
        reach: inside an instance, USD composes a prototype's descendants from
        the prototype alone (and editing the prototype would change every instance)."""
        src = self.source.GetPrimAtPath(path)
        if src and src.IsInstanceProxy():
            return None
        return self.stage.OverridePrim(path)

    def finish(self):
        """Adds the input as a sublayer: relative to the output's folder when
        saving, the input's own identifier for an in-memory result."""
        self.stage = None  # authoring is over: adding the sublayer must not recompose
        path = self.input_path
        if not path:
            return
        if Sdf.Layer.IsAnonymousLayerIdentifier(path):
            self.layer.subLayerPaths.append(path)  # a live in-memory stage
        elif self.out_path:
            self.layer.subLayerPaths.append(_rel_path(os.path.abspath(path), os.path.dirname(os.path.abspath(self.out_path))))
        else:
            self.layer.subLayerPaths.append(os.path.abspath(path))

    def save(self):
        """Writes the layer atomically (:func:`save_layer_atomic`)."""
        save_layer_atomic(self.layer, self.out_path)


def temp_path_beside(path, ext=None):
    """A new, empty file beside ``path`` for an atomic write: ``NAME.tmp-PID-XXXX EXT``.

    Created exclusively (``mkstemp``): a stale temporary file left by a killed
    run, even one of the same process id, is never reused or written through."""
    out = os.path.abspath(path)
    base, own_ext = os.path.splitext(out)
    fd, tmp = tempfile.mkstemp(prefix=f"{os.path.basename(base)}.tmp-{os.getpid()}-",
                               suffix=own_ext if ext is None else ext, dir=os.path.dirname(out))
    os.close(fd)
    return tmp


def export_layer_temp(layer, path):
    """Exports ``layer`` to a new temporary file beside ``path`` (same extension,
    so the same format) and returns its path; removed again if the export fails."""
    out = os.path.abspath(path)
    tmp = temp_path_beside(out)
    try:
        if not layer.Export(tmp):
            raise OSError(f"{out}: usd-core could not write the layer")
    except BaseException:
        remove_quietly(tmp)
        raise
    return tmp


def commit_files(pairs):
    """Renames each ``(tmp, final)`` in ``pairs``, with SIGINT and SIGTERM held
    back (in the main thread): when one is already pending nothing is renamed,
    the temporary files are removed and the interrupt is raised; one that
    arrives during the renames is raised after them, every output complete."""
    held = {signal.SIGINT, signal.SIGTERM}
    in_main = threading.current_thread() is threading.main_thread()
    old = signal.pthread_sigmask(signal.SIG_BLOCK, held) if in_main else None
    pending = set()
    try:
        pending = (held & signal.sigpending()) if in_main else set()
        if pending:
            for tmp, _ in pairs:
                remove_quietly(tmp)
        else:
            for tmp, final in pairs:
                os.replace(tmp, final)
    finally:
        if old is not None:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)  # a pending signal's handler runs here
    if pending:
        raise Interrupted(min(pending))  # the handler did not raise (a caller's own handler)


def remove_quietly(path):
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass


def save_layer_atomic(layer, path):
    """Exports ``layer`` to a temporary file beside ``path`` (same extension, so
    the same format), then renames it over ``path``: a reader never sees a
    half-written file, and a failure or an interrupt leaves none behind."""
    out = os.path.abspath(path)
    tmp = export_layer_temp(layer, out)
    try:
        commit_files([(tmp, out)])
    finally:
        remove_quietly(tmp)


def _set_results(api, ao, indirect, time):
    """``primvars:ao`` (float[]) and ``primvars:indirect`` (color3f[]), each when given."""
    if ao is not None:
        _set_primvar(api, "ao", Sdf.ValueTypeNames.FloatArray, Vt.FloatArray.FromNumpy(ao), time)
    if indirect is not None:
        _set_primvar(api, "indirect", Sdf.ValueTypeNames.Color3fArray, Vt.Vec3fArray.FromNumpy(indirect), time)


def _set_primvar(api, name, type_name, value, time):
    pv = api.GetPrimvar(name)
    # A primvar the prim's schemas declare (displayColor on every Gprim, ours
    # once HairGIPointsAPI is applied) exists before it is authored: author the
    # interpolation all the same, or it reads as constant.
    if not pv or not pv.HasAuthoredInterpolation():
        pv = api.CreatePrimvar(name, type_name, UsdGeom.Tokens.vertex)
    pv.Set(value, time)
