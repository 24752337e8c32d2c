"""Ray-traced reference ambient occlusion for hairgi's results (Intel Embree).

The reference is independent of the Rust core: curves are evaluated here, in
numpy, from the USD attributes (type, basis, wrap, phantom points of pinned
curves, widths of every interpolation) and turned into triangulated tubes of
their world-space diameter; meshes are fan-triangulated. Every curve of every
visible ``BasisCurves`` prim takes part (not only the fraction hairgi bakes),
and every visible ``Mesh``. Rays are traced with embreex (``pip install
embreex``), Embree's Python binding, through its triangle API.

Conventions (the same as hairgi's output):

- World space: ``ComputeLocalToWorldTransform`` at the time code; positions are
  stored relative to :attr:`GroundTruthScene.origin` (subtracted in float64)
  because Embree works in float32.
- Widths are USD diameters in object space; they scale to world space by the
  cube root of ``|det|`` of the linear part of world_from_object (as hairgi).
- AO: 0 = open, 1 = fully occluded, cosine-weighted about the normal. The
  estimate over K rays is the occluded fraction of K cosine-distributed
  directions; its standard error is ``sqrt(ao (1 - ao) / K)``.

See ``docs/verify.md`` for the method and its limits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from pxr import Usd, UsdGeom

#: Tube sides (polygon corners per ring).
DEFAULT_SIDES = 8
#: Rings per cubic segment (linear curves: one per segment, they are straight).
DEFAULT_RINGS_PER_SEGMENT = 4
#: Hair diameter used for a prim without usable widths, scene units of a
#: centimetre stage (hairgi's ``bake.default_width``: 0.1 mm, converted with the
#: stage's metersPerUnit, ``hairgi.units``; ``read_hair`` does the same).
DEFAULT_WIDTH = 0.01
#: A receiver's own strand does not occlude it within this many local hair
#: widths of arc length either side (plus the ring interval containing it),
#: and a ray leaving the own strand (it starts on the axis) never counts: the
#: receiver stands for a point on the strand's surface, and a ray from there
#: meets the strand only again where it curls back.
OWN_STRAND_WINDOW_WIDTHS = 4.0
#: Rays are re-cast past an ignored own-strand hit at most this many times.
MAX_RECASTS = 16
#: Default ray-origin offset along the normal, as a fraction of the scene's
#: bounding-box diagonal (float32 positions near the origin resolve ~1e-7 of it).
DEFAULT_BIAS_FRACTION = 1e-5
#: Rays per embreex call (memory bound: ~100 bytes per ray in flight).
RAY_BATCH = 1 << 20

_TYPES = ("linear", "cubic")
_BASES = ("bezier", "bspline", "catmullRom")
_WRAPS = ("nonperiodic", "periodic", "pinned")


def _embree():
    try:
        from embreex import mesh_construction, rtcore_scene
    except ImportError as exc:  # pragma: no cover - the message is the point
        raise ImportError("hairgi.groundtruth needs embreex (Intel Embree's Python binding): "
                          "pip install embreex==4.4.0.post1") from exc
    return rtcore_scene, mesh_construction


# ---------------------------------------------------------------- curves


def cubic_weights(basis: str, t: np.ndarray) -> np.ndarray:
    """The 4 basis weights at segment parameters ``t`` (shape ``t.shape + (4,)``)."""
    t = np.asarray(t, dtype=np.float64)
    t2, t3 = t * t, t * t * t
    s = 1.0 - t
    if basis == "bezier":
        w = (s * s * s, 3 * t * s * s, 3 * t2 * s, t3)
    elif basis == "bspline":
        w = (s * s * s / 6, (3 * t3 - 6 * t2 + 4) / 6, (-3 * t3 + 3 * t2 + 3 * t + 1) / 6, t3 / 6)
    elif basis == "catmullRom":
        w = (0.5 * (-t3 + 2 * t2 - t), 0.5 * (3 * t3 - 5 * t2 + 2), 0.5 * (-3 * t3 + 4 * t2 + t), 0.5 * (t3 - t2))
    else:
        raise ValueError(f"unknown basis {basis!r}")
    return np.stack(w, axis=-1)


def cubic_weight_derivs(basis: str, t: np.ndarray) -> np.ndarray:
    """d/dt of :func:`cubic_weights`."""
    t = np.asarray(t, dtype=np.float64)
    t2 = t * t
    s = 1.0 - t
    if basis == "bezier":
        w = (-3 * s * s, 3 * s * s - 6 * t * s, 6 * t * s - 3 * t2, 3 * t2)
    elif basis == "bspline":
        w = (-s * s / 2, (9 * t2 - 12 * t) / 6, (-9 * t2 + 6 * t + 3) / 6, t2 / 2)
    elif basis == "catmullRom":
        w = (0.5 * (-3 * t2 + 4 * t - 1), 0.5 * (9 * t2 - 10 * t), 0.5 * (-9 * t2 + 8 * t + 1), 0.5 * (3 * t2 - 2 * t))
    else:
        raise ValueError(f"unknown basis {basis!r}")
    return np.stack(w, axis=-1)


def vstep(ctype: str, basis: str) -> int:
    return 3 if (ctype == "cubic" and basis == "bezier") else 1


def has_phantoms(ctype: str, basis: str, wrap: str) -> bool:
    return ctype == "cubic" and wrap == "pinned" and basis != "bezier"


def n_segments(ctype: str, basis: str, wrap: str, n: int) -> int:
    """Segments of a curve of ``n`` CVs; 0 when the count is unusable (the schema's table)."""
    step = vstep(ctype, basis)
    if ctype == "linear":
        if wrap == "periodic":
            return n if n >= 3 else 0
        return n - 1 if n >= 2 else 0
    if has_phantoms(ctype, basis, wrap):
        return n - 1 if n >= 2 else 0
    if wrap == "periodic":
        return n // step if (n >= 3 and n % step == 0) else 0
    return (n - 4) // step + 1 if (n >= 4 and (n - 4) % step == 0) else 0


def segment_cv_indices(ctype: str, basis: str, wrap: str, n: int) -> np.ndarray:
    """``(segments, 4)`` (cubic) or ``(segments, 2)`` (linear) indices into the
    curve's CVs, with phantoms: index -1 is ``2 P0 - P1``, ``n`` is ``2 P[n-1] - P[n-2]``."""
    segs = n_segments(ctype, basis, wrap, n)
    k = np.arange(segs)
    if ctype == "linear":
        b = (k + 1) % n if wrap == "periodic" else k + 1
        return np.stack([k, b], axis=1)
    if has_phantoms(ctype, basis, wrap):
        return k[:, None] + np.arange(-1, 3)[None, :]
    base = k * vstep(ctype, basis)
    idx = base[:, None] + np.arange(4)[None, :]
    return idx % n if wrap == "periodic" else idx


def _with_phantoms(values: np.ndarray) -> np.ndarray:
    """Values (n, ...) extended to (n + 2, ...): ``2 v0 - v1`` first, ``2 v[n-1] - v[n-2]`` last."""
    first = 2 * values[0] - values[1]
    last = 2 * values[-1] - values[-2]
    return np.concatenate([first[None], values, last[None]], axis=0)


def evaluate_curve(ctype, basis, wrap, cvs, u):
    """Positions and d/du at curve parameters ``u`` in [0, 1] (uniform in segment
    parameter: segment k of n covers [k/n, (k+1)/n]). ``cvs``: (n, d) array."""
    cvs = np.asarray(cvs, dtype=np.float64)
    n = len(cvs)
    segs = n_segments(ctype, basis, wrap, n)
    if segs == 0:
        raise ValueError(f"{n} CVs is not a valid {ctype} {basis} {wrap} curve")
    idx = segment_cv_indices(ctype, basis, wrap, n)
    ext = _with_phantoms(cvs) if has_phantoms(ctype, basis, wrap) else cvs
    off = 1 if has_phantoms(ctype, basis, wrap) else 0
    s = np.clip(np.asarray(u, dtype=np.float64), 0.0, 1.0) * segs
    k = np.minimum(s.astype(np.int64), segs - 1)
    t = s - k
    v = ext[idx[k] + off]  # (m, 2 or 4, d)
    if ctype == "linear":
        pos = v[:, 0] * (1 - t)[:, None] + v[:, 1] * t[:, None]
        der = (v[:, 1] - v[:, 0]) * segs
        return pos, der
    w = cubic_weights(basis, t)
    wd = cubic_weight_derivs(basis, t)
    pos = np.einsum("mj,mjd->md", w, v)
    der = np.einsum("mj,mjd->md", wd, v) * segs
    return pos, der


def _varying_counts(ctype, basis, wrap, counts):
    """Per-curve varying value counts under the schema doc and usd-core 26.11's sizing."""
    doc, core = [], []
    for n in counts:
        segs = n_segments(ctype, basis, wrap, int(n))
        if wrap == "periodic":
            doc.append(segs)
            core.append(n + 1 if ctype == "linear" else segs)
        else:
            doc.append(segs + 1 if segs else (1 if n > 0 else 0))
            if ctype == "cubic" and basis != "bezier" and wrap == "pinned":
                core.append((n - 4) // vstep(ctype, basis) + 2 if n >= 4 else 0)
            else:
                core.append(segs + 1 if segs else 0)
    return np.array(doc), np.array(core)


def curve_widths(ctype, basis, wrap, counts, widths, interp):
    """Per-curve functions' data: for curve i, ``(kind, values)`` where kind is
    'const', 'vertex' (per CV, basis-interpolated) or 'varying' (linear over u).
    Returns None when the widths cannot be sized (then the default is used)."""
    counts = np.asarray(counts, dtype=np.int64)
    widths = np.asarray(widths, dtype=np.float64).reshape(-1)
    nc = len(counts)
    if len(widths) == 1:
        return [("const", widths[:1])] * nc
    if interp == "constant":
        return [("const", widths[:1])] * nc if len(widths) >= 1 else None
    if interp == "uniform":
        return [("const", widths[i:i + 1]) for i in range(nc)] if len(widths) == nc else None
    if interp == "vertex":
        if len(widths) != counts.sum():
            return None
        starts = np.concatenate([[0], np.cumsum(counts)])
        return [("vertex", widths[starts[i]:starts[i + 1]]) for i in range(nc)]
    if interp in ("varying", "faceVarying"):
        doc, core = _varying_counts(ctype, basis, wrap, counts)
        for sizes, wraps in ((doc, wrap == "periodic"), (core, False)):
            if len(widths) == sizes.sum():
                starts = np.concatenate([[0], np.cumsum(sizes)])
                return [("varying_wrap" if wraps else "varying", widths[starts[i]:starts[i + 1]]) for i in range(nc)]
        return None
    return None


def eval_width(ctype, basis, wrap, kind_values, u):
    kind, v = kind_values
    u = np.asarray(u, dtype=np.float64)
    if kind == "const" or len(v) == 1:
        return np.full(u.shape, float(v[0]))
    if kind == "vertex":
        w, _ = evaluate_curve(ctype, basis, wrap, v[:, None], u)
        return np.maximum(w[:, 0], 0.0)
    m = len(v)
    pieces = m if kind == "varying_wrap" else m - 1
    s = np.clip(u, 0, 1) * pieces
    k = np.minimum(s.astype(np.int64), pieces - 1)
    t = s - k
    return np.maximum(v[k] * (1 - t) + v[(k + 1) % m] * t, 0.0)


# ---------------------------------------------------------------- stage


def visible_prims(stage, time):
    """Visible BasisCurves and Mesh prims (default/render purpose, active, loaded)."""
    curves, meshes = [], []
    predicate = Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate)
    it = iter(Usd.PrimRange.Stage(stage, predicate))
    for prim in it:
        if prim.IsA(UsdGeom.Imageable):
            img = UsdGeom.Imageable(prim)
            if img.GetVisibilityAttr().Get(time) == UsdGeom.Tokens.invisible:
                it.PruneChildren()
                continue
            if img.GetPurposeAttr().Get() in (UsdGeom.Tokens.guide, UsdGeom.Tokens.proxy):
                it.PruneChildren()
                continue
        if prim.IsA(UsdGeom.BasisCurves):
            curves.append(prim)
        elif prim.IsA(UsdGeom.Mesh):
            meshes.append(prim)
    return curves, meshes


def _get(attr, time):
    if not attr:
        return None
    v = attr.Get(time)
    if v is None and time.IsDefault() and attr.GetNumTimeSamples() > 0:
        v = attr.Get(Usd.TimeCode.EarliestTime())
    return v


def _world(prim, time):
    return np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(time), dtype=np.float64)


def _apply(m, p):
    return p @ m[:3, :3] + m[3, :3]  # USD row vectors: p' = p M


@dataclass
class HairCurvesWorld:
    """One BasisCurves prim evaluated in world space (float64)."""

    path: str
    ctype: str
    basis: str
    wrap: str
    counts: np.ndarray
    cvs_world: list  # per curve (n, 3) or None when invalid
    widths: list  # per curve (kind, values) in world scale
    width_scale: float
    #: Per channel (R, G, B), per curve (kind, values) of ``primvars:displayColor``
    #: (the bake's hair albedo); None: the bake's default grey.
    colors: list | None = None


def read_hair(prim, time) -> HairCurvesWorld | None:
    c = UsdGeom.BasisCurves(prim)
    ctype, basis, wrap = _get(c.GetTypeAttr(), time), _get(c.GetBasisAttr(), time), _get(c.GetWrapAttr(), time)
    basis = basis or "bezier"
    if ctype not in _TYPES or wrap not in _WRAPS or (ctype == "cubic" and basis not in _BASES):
        return None
    pts = _get(c.GetPointsAttr(), time)
    counts = _get(c.GetCurveVertexCountsAttr(), time)
    if pts is None or counts is None:
        return None
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
    counts = np.maximum(np.asarray(counts, dtype=np.int64), 0)
    if counts.sum() != len(pts):
        return None
    m = _world(prim, time)
    scale = abs(np.linalg.det(m[:3, :3])) ** (1.0 / 3.0)
    if not (math.isfinite(scale) and scale > 0):
        scale = 1.0
    pw = _apply(m, pts)
    starts = np.concatenate([[0], np.cumsum(counts)])
    cvs = []
    for i in range(len(counts)):
        seg = pw[starts[i]:starts[i + 1]]
        ok = n_segments(str(ctype), str(basis), str(wrap), int(counts[i])) > 0 and np.all(np.isfinite(seg))
        cvs.append(seg if ok else None)
    widths = None
    wattr = c.GetWidthsAttr()
    if wattr.HasAuthoredValue():
        wv = _get(wattr, time)
        if wv is not None and len(wv) > 0:
            widths = curve_widths(str(ctype), str(basis), str(wrap), counts, np.asarray(wv), str(c.GetWidthsInterpolation()))
    if widths is None:
        from .units import default_width

        widths = [("const", np.array([default_width(prim.GetStage())]))] * len(counts)
    widths = [(k, v * scale) for k, v in widths]
    colors = _hair_colors(prim, time, str(ctype), str(basis), str(wrap), counts)
    return HairCurvesWorld(str(prim.GetPath()), str(ctype), str(basis), str(wrap), counts, cvs, widths, scale, colors)


#: The bake's hair albedo for a prim without a usable displayColor (``bake.default_color``).
DEFAULT_HAIR_ALBEDO = 0.18
#: The bake's mesh albedo without a material diffuseColor or displayColor (``gi::DEFAULT_ALBEDO``).
DEFAULT_MESH_ALBEDO = 0.18


def _hair_colors(prim, time, ctype, basis, wrap, counts):
    """``primvars:displayColor`` of a curves prim as three per-curve width-like
    specs (:func:`curve_widths`), sized as the bake sizes it; None when absent
    or unusable (the bake's default grey)."""
    pv = UsdGeom.PrimvarsAPI(prim).GetPrimvar("displayColor")
    if not pv or not pv.HasAuthoredValue():
        return None
    value = _get(pv.GetAttr(), time)
    if value is None or len(value) == 0:
        return None
    try:
        values = np.asarray(value, dtype=np.float64).reshape(-1, 3)
    except ValueError:
        return None
    interp = str(pv.GetInterpolation())
    if len(values) == 1 and not pv.HasAuthoredInterpolation():
        interp = "constant"
    out = []
    for ch in range(3):
        spec = curve_widths(ctype, basis, wrap, counts, values[:, ch], interp)
        if spec is None:
            return None
        out.append(spec)
    return out


def hair_albedo(hair: HairCurvesWorld, curves, u):
    """The bake's hair albedo (displayColor at (curve, u) with the curve's
    basis, ≥ 0) at hits on curves ``curves`` (int array) and parameters ``u``;
    (N, 3)."""
    curves = np.asarray(curves, dtype=np.int64)
    u = np.asarray(u, dtype=np.float64)
    out = np.full((len(curves), 3), DEFAULT_HAIR_ALBEDO)
    if hair.colors is None:
        return out
    for ch in range(3):
        specs = hair.colors[ch]
        for c in np.unique(curves):
            sel = curves == c
            out[sel, ch] = eval_width(hair.ctype, hair.basis, hair.wrap, specs[int(c)], u[sel])
    return np.maximum(out, 0.0)


def mesh_vertex_albedo(prim, time):
    """Per-vertex albedo of a Mesh as the bake computes it: the bound
    UsdPreviewSurface's constant ``diffuseColor``, else ``primvars:displayColor``
    (constant, vertex / varying; uniform and faceVarying averaged over the
    faces / corners around each vertex), clamped to [0, 1]; the default grey
    where missing or unusable. (N, 3)."""
    from .usd_io import _material_diffuse

    mesh = UsdGeom.Mesh(prim)
    pts = _get(mesh.GetPointsAttr(), time)
    n = 0 if pts is None else len(pts)
    default = np.full((n, 3), DEFAULT_MESH_ALBEDO)
    spec = _material_diffuse(prim, time)
    if spec is not None:
        values, interp = np.asarray(spec["values"], dtype=np.float64).reshape(-1, 3), "constant"
    else:
        pv = UsdGeom.PrimvarsAPI(prim).GetPrimvar("displayColor")
        if not pv or not pv.HasAuthoredValue() or _get(pv.GetAttr(), time) is None:
            return default
        try:
            values = np.asarray(_get(pv.GetAttr(), time), dtype=np.float64).reshape(-1, 3)
        except ValueError:
            return default
        interp = str(pv.GetInterpolation())
    if len(values) == 0 or not np.all(np.isfinite(values)):
        return default
    values = np.clip(values, 0.0, 1.0)
    if interp == "constant" or len(values) == 1:
        return np.broadcast_to(values[:1], (n, 3)).copy()
    if interp in ("vertex", "varying"):
        return values[:n].copy() if len(values) == n else default
    fvc = np.asarray(_get(mesh.GetFaceVertexCountsAttr(), time) or [], dtype=np.int64)
    fvi = np.asarray(_get(mesh.GetFaceVertexIndicesAttr(), time) or [], dtype=np.int64)
    if fvc.sum() != len(fvi):
        return default
    if interp == "uniform" and len(values) == len(fvc):
        per_corner = np.repeat(values, fvc, axis=0)
    elif interp == "faceVarying" and len(values) == len(fvi):
        per_corner = values
    else:
        return default
    ok = (fvi >= 0) & (fvi < n)
    acc = np.zeros((n, 3))
    cnt = np.zeros(n)
    np.add.at(acc, fvi[ok], per_corner[ok])
    np.add.at(cnt, fvi[ok], 1.0)
    return np.where(cnt[:, None] > 0, acc / np.maximum(cnt, 1)[:, None], DEFAULT_MESH_ALBEDO)


def mesh_shading(points, tris, vertex_albedo):
    """``(unit face normals (T, 3), vertex albedo (N, 3), triangles)`` of a mesh, for hits on it."""
    tris = np.asarray(tris, dtype=np.int64)
    if vertex_albedo is None or len(vertex_albedo) != len(points):
        vertex_albedo = np.full((len(points), 3), DEFAULT_MESH_ALBEDO)
    if len(tris) == 0:
        return np.zeros((0, 3)), vertex_albedo, tris
    a, b, c = points[tris[:, 0]], points[tris[:, 1]], points[tris[:, 2]]
    fn = np.cross(b - a, c - a)
    length = np.linalg.norm(fn, axis=1, keepdims=True)
    return np.where(length > 0, fn / np.where(length > 0, length, 1), 0.0), vertex_albedo, tris


def facing_unit(normals, directions):
    """Unit ``normals`` (N, 3), each flipped to face against its ray direction."""
    nn = np.asarray(normals, dtype=np.float64)
    length = np.linalg.norm(nn, axis=1, keepdims=True)
    nn = np.where(length > 0, nn / np.where(length > 0, length, 1), 0.0)
    flip = np.einsum("ij,ij->i", nn, np.asarray(directions, dtype=np.float64)) > 0
    nn[flip] *= -1
    return nn


@dataclass
class Hits:
    """Closest accepted hits of a batch of rays: ``hit`` (N,) bool; ``pos``
    (N, 3) relative to the scene's origin; ``normal`` (N, 3) unit, facing the
    ray (a strand: the round surface's normal at the hit; a mesh: the face
    normal); ``albedo`` (N, 3); ``kind`` 0 none, 1 hair, 2 mesh."""

    hit: np.ndarray
    pos: np.ndarray
    normal: np.ndarray
    albedo: np.ndarray
    kind: np.ndarray


def read_mesh_world(prim, time):
    """World-space points, fan triangles (holes and bad faces skipped) and
    area-weighted vertex normals (orientation respected) of one Mesh."""
    mesh = UsdGeom.Mesh(prim)
    pts = _get(mesh.GetPointsAttr(), time)
    fvc = _get(mesh.GetFaceVertexCountsAttr(), time)
    fvi = _get(mesh.GetFaceVertexIndicesAttr(), time)
    holes = _get(mesh.GetHoleIndicesAttr(), time)
    pts = np.asarray(pts if pts is not None else [], dtype=np.float64).reshape(-1, 3)
    fvc = np.asarray(fvc if fvc is not None else [], dtype=np.int64)
    fvi = np.asarray(fvi if fvi is not None else [], dtype=np.int64)
    pw = _apply(_world(prim, time), pts) if len(pts) else pts
    tris = fan_triangles(fvc, fvi, len(pts), np.asarray(holes if holes is not None else [], dtype=np.int64))
    if _get(mesh.GetOrientationAttr(), time) == UsdGeom.Tokens.leftHanded:
        tris = tris[:, ::-1]
    return pw, tris, vertex_normals(pw, tris)


def vertex_edge(points, tris):
    """Per vertex, the direction to the next vertex of the first triangle that
    uses it (zero for unused vertices): a tangent that moves with the mesh."""
    out = np.zeros_like(points)
    if len(tris) == 0:
        return out
    flat = tris.reshape(-1)
    nxt = tris[:, [1, 2, 0]].reshape(-1)
    v, first = np.unique(flat, return_index=True)
    out[v] = points[nxt[first]] - points[v]
    return out


def fan_triangles(counts, indices, n_points, holes=()):
    """Fan triangulation ``(v0, vk, vk+1)`` of each face; faces that are holes,
    have fewer than 3 vertices or out-of-range indices are skipped."""
    counts = np.asarray(counts, dtype=np.int64)
    indices = np.asarray(indices, dtype=np.int64)
    if counts.sum() != len(indices) or len(counts) == 0:
        return np.zeros((0, 3), dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)])[:-1]
    hole = np.zeros(len(counts), dtype=bool)
    h = np.asarray(holes, dtype=np.int64)
    hole[h[(h >= 0) & (h < len(counts))]] = True
    bad_index = (indices < 0) | (indices >= n_points)
    bad_face = np.add.reduceat(bad_index.astype(np.int64), starts) > 0 if len(indices) else np.zeros(len(counts), bool)
    bad_face |= counts < 3
    out = []
    for k in range(1, int(counts.max(initial=0)) - 1):
        f = np.nonzero((counts > k + 1) & ~hole & ~bad_face)[0]
        if len(f) == 0:
            continue
        s = starts[f]
        out.append(np.stack([indices[s], indices[s + k], indices[s + k + 1]], axis=1))
    tris = np.concatenate(out) if out else np.zeros((0, 3), dtype=np.int64)
    keep = (tris[:, 0] != tris[:, 1]) & (tris[:, 1] != tris[:, 2]) & (tris[:, 0] != tris[:, 2])
    return tris[keep]


def vertex_normals(points, tris):
    """Area-weighted vertex normals (zero for vertices on no triangle)."""
    n = np.zeros_like(points)
    if len(tris):
        a, b, c = points[tris[:, 0]], points[tris[:, 1]], points[tris[:, 2]]
        fn = np.cross(b - a, c - a)
        for j in range(3):
            np.add.at(n, tris[:, j], fn)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.where(length > 0, n / np.where(length > 0, length, 1), 0.0)


# ---------------------------------------------------------------- tubes


@dataclass
class Tube:
    """Triangles of the tubes of one hair prim, with what each triangle belongs to."""

    vertices: np.ndarray  # (V, 3) float64 world
    triangles: np.ndarray  # (T, 3) int
    tri_curve: np.ndarray  # (T,) curve index within the prim
    tri_s0: np.ndarray  # (T,) arc length at the triangle's first ring
    tri_s1: np.ndarray  # (T,) arc length at its second ring
    tri_out: np.ndarray  # (T, 3) float32 outward direction (from the axis)
    ring_u: list = field(default_factory=list)  # per curve: u of each ring (None when invalid)
    ring_s: list = field(default_factory=list)  # per curve: arc length of each ring
    ring_w: list = field(default_factory=list)  # per curve: diameter at each ring
    ring_t: list = field(default_factory=list)  # per curve: unit tangent at each ring
    ring_p: list = field(default_factory=list)  # per curve: axis position at each ring (world)
    tri_ring: np.ndarray = None  # (T,) the triangle's first ring within its curve


def _perpendicular(t):
    a = np.where(np.abs(t[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    n = np.cross(t, a)
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def strand_rings(hair: HairCurvesWorld, curves, rings_per_segment=DEFAULT_RINGS_PER_SEGMENT):
    """The tube rings of ``curves`` (indices of valid curves of ``hair`` with one
    CV count): ``(u, positions, diameters, unit tangents)``, ``u`` (R,) and the
    rest (len(curves), R, ...). R = segments × ``rings_per_segment`` + 1 for a
    cubic curve, segments + 1 for a linear one. The tubes are built on these
    rings, and the native-curve truth (:mod:`hairgi.native_curves`) takes its
    own-strand windows and ray frames from them, so both see the same."""
    idx = list(curves)
    n_cv = len(hair.cvs_world[idx[0]])
    segs = n_segments(hair.ctype, hair.basis, hair.wrap, n_cv)
    per = 1 if hair.ctype == "linear" else int(rings_per_segment)
    u = np.linspace(0.0, 1.0, segs * per + 1)
    n_rings = len(u)
    pos = np.empty((len(idx), n_rings, 3))
    der = np.empty((len(idx), n_rings, 3))
    wid = np.empty((len(idx), n_rings))
    for j, i in enumerate(idx):
        pos[j], der[j] = evaluate_curve(hair.ctype, hair.basis, hair.wrap, hair.cvs_world[i], u)
        wid[j] = eval_width(hair.ctype, hair.basis, hair.wrap, hair.widths[i], u)
    if hair.ctype == "linear":
        # A straight segment's direction; at a corner, the mean of the two.
        d = np.diff(pos, axis=1)
        tan = np.concatenate([d[:, :1], d[:, :-1] + d[:, 1:], d[:, -1:]], axis=1)
    else:
        tan = der.copy()
        fd = np.gradient(pos, axis=1)
        bad = np.linalg.norm(tan, axis=2) < 1e-12
        tan[bad] = fd[bad]
    tl = np.linalg.norm(tan, axis=2, keepdims=True)
    tan = np.where(tl > 0, tan / np.where(tl > 0, tl, 1), np.array([0, 0, 1.0]))
    return u, pos, wid, tan


def ring_arc_lengths(pos):
    """Arc length at each ring (polyline through the rings), (curves, R)."""
    seg_len = np.linalg.norm(np.diff(pos, axis=1), axis=2)
    return np.concatenate([np.zeros((len(pos), 1)), np.cumsum(seg_len, axis=1)], axis=1)


def build_tubes(hair: HairCurvesWorld, sides=DEFAULT_SIDES, rings_per_segment=DEFAULT_RINGS_PER_SEGMENT) -> Tube:
    """Triangulated tubes around every valid curve of ``hair``.

    Ring corners sit at ``R = r π / (m sin(π/m))`` from the axis (r = width/2,
    m = sides), so the m-gon's perimeter, hence its mean projected width
    (Cauchy), equals the true diameter. Frames are parallel-transported along
    the curve. Ends are open.
    """
    m = int(sides)
    ang = 2 * np.pi * np.arange(m) / m
    r_factor = np.pi / (m * np.sin(np.pi / m))
    groups = {}
    for i, cv in enumerate(hair.cvs_world):
        if cv is not None:
            groups.setdefault(len(cv), []).append(i)
    verts, tris, tri_curve, tri_s0, tri_s1, tri_out = [], [], [], [], [], []
    n_curves = len(hair.cvs_world)
    ring_u, ring_s, ring_w, ring_t = [None] * n_curves, [None] * n_curves, [None] * n_curves, [None] * n_curves
    ring_p = [None] * n_curves
    tri_ring = []
    v_base = 0
    for n_cv, idx in sorted(groups.items()):
        u, pos, wid, tan = strand_rings(hair, idx, rings_per_segment)
        n_rings = len(u)
        frame_n = np.empty_like(pos)
        frame_n[:, 0] = _perpendicular(tan[:, 0])
        for k in range(1, n_rings):
            prev = frame_n[:, k - 1]
            t = tan[:, k]
            q = prev - np.sum(prev * t, axis=1, keepdims=True) * t
            ql = np.linalg.norm(q, axis=1, keepdims=True)
            fresh = _perpendicular(t)
            frame_n[:, k] = np.where(ql > 1e-9, q / np.where(ql > 1e-9, ql, 1), fresh)
        frame_b = np.cross(tan, frame_n)
        radius = 0.5 * wid * r_factor
        ring = (pos[:, :, None, :] + radius[:, :, None, None]
                * (np.cos(ang)[None, None, :, None] * frame_n[:, :, None, :]
                   + np.sin(ang)[None, None, :, None] * frame_b[:, :, None, :]))
        verts.append(ring.reshape(-1, 3))
        # Triangles between ring k and k + 1 of each curve.
        c = np.arange(len(idx))[:, None, None]
        k = np.arange(n_rings - 1)[None, :, None]
        a = np.arange(m)[None, None, :]
        b = (a + 1) % m
        def vid(cc, kk, aa):
            return v_base + (cc * n_rings + kk) * m + aa
        q00, q01 = vid(c, k, a), vid(c, k, b)
        q10, q11 = vid(c, k + 1, a), vid(c, k + 1, b)
        t1 = np.stack(np.broadcast_arrays(q00, q10, q11), axis=-1).reshape(-1, 3)
        t2 = np.stack(np.broadcast_arrays(q00, q11, q01), axis=-1).reshape(-1, 3)
        s = ring_arc_lengths(pos)
        shape = (len(idx), n_rings - 1, m)
        cur = np.broadcast_to(np.asarray(idx)[:, None, None], shape).reshape(-1)
        s0 = np.broadcast_to(s[:, :-1, None], shape).reshape(-1)
        s1 = np.broadcast_to(s[:, 1:, None], shape).reshape(-1)
        # Outward: from the axis to the middle of the quad's edge on ring k.
        mid = 0.5 * (np.cos(ang) + np.cos(ang + 2 * np.pi / m))[None, None, :, None] * frame_n[:, :-1, None, :] \
            + 0.5 * (np.sin(ang) + np.sin(ang + 2 * np.pi / m))[None, None, :, None] * frame_b[:, :-1, None, :]
        out = mid.reshape(-1, 3).astype(np.float32)
        tri_out += [out, out]
        tris += [t1, t2]
        tri_curve += [cur, cur]
        tri_s0 += [s0, s0]
        tri_s1 += [s1, s1]
        kr = np.broadcast_to(np.arange(n_rings - 1)[None, :, None], shape).reshape(-1)
        tri_ring += [kr, kr]
        for j, i in enumerate(idx):
            ring_u[i], ring_s[i], ring_w[i], ring_t[i] = u, s[j], wid[j], tan[j]
            ring_p[i] = pos[j]
        v_base += len(idx) * n_rings * m
    if not verts:
        z = np.zeros(0)
        return Tube(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), z.astype(np.int64), z, z,
                    np.zeros((0, 3), dtype=np.float32), ring_u, ring_s, ring_w, ring_t, ring_p, z.astype(np.int64))
    return Tube(np.concatenate(verts), np.concatenate(tris), np.concatenate(tri_curve),
                np.concatenate(tri_s0), np.concatenate(tri_s1), np.concatenate(tri_out), ring_u, ring_s, ring_w, ring_t,
                ring_p, np.concatenate(tri_ring))


# ---------------------------------------------------------------- sampling


_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_GOLD = np.uint64(0x9E3779B97F4A7C15)


def _splitmix(x):
    x = np.asarray(x, dtype=np.uint64)
    with np.errstate(over="ignore"):
        x = x + _GOLD
        x = (x ^ (x >> np.uint64(30))) * _M1
        x = (x ^ (x >> np.uint64(27))) * _M2
        return x ^ (x >> np.uint64(31))


def uniform_pairs(stream_ids, n_rays, seed):
    """Two uniforms in [0, 1) per (stream, ray): a counter-based hash, so a
    point's directions depend only on (seed, its stream id, ray index), not on
    which other points are traced with it."""
    sid = np.asarray(stream_ids, dtype=np.uint64).reshape(-1, 1)
    j = np.arange(n_rays, dtype=np.uint64).reshape(1, -1)
    with np.errstate(over="ignore"):
        key = _splitmix(_splitmix(sid ^ _splitmix(np.uint64(seed & 0xFFFFFFFFFFFFFFFF))) + j * np.uint64(2))
        h1 = _splitmix(key)
        h2 = _splitmix(key + np.uint64(1))
    scale = 1.0 / float(1 << 53)
    return (h1 >> np.uint64(11)).astype(np.float64) * scale, (h2 >> np.uint64(11)).astype(np.float64) * scale


def stream_id(*parts):
    """A 64-bit stream id from integers (e.g. prim hash, curve index, u bits)."""
    h = np.uint64(0)
    for p in parts:
        h = _splitmix(np.asarray(h, dtype=np.uint64) ^ np.asarray(p, dtype=np.uint64))
    return h


def orthonormal_basis(n):
    """Two unit tangents per unit normal (Duff et al. 2017, branchless ONB)."""
    sign = np.where(n[:, 2] >= 0, 1.0, -1.0)
    a = -1.0 / (sign + n[:, 2])
    b = n[:, 0] * n[:, 1] * a
    t = np.stack([1 + sign * n[:, 0] ** 2 * a, sign * b, -sign * n[:, 0]], axis=1)
    s = np.stack([b, sign + n[:, 1] ** 2 * a, -n[:, 1]], axis=1)
    return t, s


def tangent_frame(normals, reference=None):
    """Two unit tangents per unit normal: the first along ``reference`` projected
    onto the tangent plane (so a frame that moves with the geometry keeps its
    azimuth), else, where that is degenerate, a branchless ONB."""
    t, s = orthonormal_basis(normals)
    if reference is None:
        return t, s
    r = np.asarray(reference, dtype=np.float64).reshape(-1, 3)
    r = r - np.sum(r * normals, axis=1, keepdims=True) * normals
    length = np.linalg.norm(r, axis=1, keepdims=True)
    ok = length[:, 0] > 1e-9
    t = np.where(ok[:, None], r / np.where(ok[:, None], length, 1), t)
    s = np.where(ok[:, None], np.cross(normals, t), s)
    return t, s


def cosine_directions(normals, u1, u2, reference=None):
    """Cosine-distributed directions about ``normals`` (N, 3) from uniforms (N, K);
    azimuth 0 along ``reference`` (see :func:`tangent_frame`). Returns (N, K, 3) float32."""
    r = np.sqrt(u1).astype(np.float32)
    phi = (2 * np.pi * u2).astype(np.float32)
    z = np.sqrt(np.maximum(0.0, 1 - u1)).astype(np.float32)
    x, y = r * np.cos(phi), r * np.sin(phi)
    t, s = (a.astype(np.float32) for a in tangent_frame(normals, reference))
    n = normals.astype(np.float32)
    out = np.empty(u1.shape + (3,), dtype=np.float32)
    for c in range(3):
        out[..., c] = x * t[:, None, c] + y * s[:, None, c] + z * n[:, None, c]
    return out


# ---------------------------------------------------------------- scene


# What reading a damaged prim raises: numpy on values of the wrong type or shape,
# pxr (Tf.ErrorException is a RuntimeError) on transforms it refuses.
_UNREADABLE = (ValueError, TypeError, IndexError, OverflowError, RuntimeError)


class GroundTruthScene:
    """Every visible hair curve (as tubes) and mesh of a stage at one time, in Embree.

    ``GroundTruthScene(stage, time)``; then :meth:`ambient_occlusion`.
    """

    def __init__(self, stage, time=None, *, sides=DEFAULT_SIDES, rings_per_segment=DEFAULT_RINGS_PER_SEGMENT):
        rtcore_scene, mesh_construction = _embree()
        if time is None:
            time = Usd.TimeCode.Default()
        elif not isinstance(time, Usd.TimeCode):
            time = Usd.TimeCode(float(time))
        self.time = time
        curve_prims, mesh_prims = visible_prims(stage, time)
        self.hair = {}  # path -> (HairCurvesWorld, Tube, geom id)
        self.meshes = {}  # path -> (points, tris, normals, geom id)
        self._mesh_albedo = {}  # path -> per-vertex albedo (the bake's rule)
        parts = []
        # Prims the bake skips (attributes of the wrong type, transforms usd-core
        # refuses) are left out here too, and listed.
        self.skipped = []
        for prim in curve_prims:
            try:
                h = read_hair(prim, time)
            except _UNREADABLE as exc:
                self.skipped.append((str(prim.GetPath()), type(exc).__name__))
                continue
            if h is None:
                continue
            tube = build_tubes(h, sides, rings_per_segment)
            if len(tube.triangles):
                parts.append(("hair", h.path, h, tube))
        for prim in mesh_prims:
            try:
                pw, tris, nrm = read_mesh_world(prim, time)
            except _UNREADABLE as exc:
                self.skipped.append((str(prim.GetPath()), type(exc).__name__))
                continue
            self.meshes[str(prim.GetPath())] = (pw, tris, nrm, -1)
            try:
                self._mesh_albedo[str(prim.GetPath())] = mesh_vertex_albedo(prim, time)
            except _UNREADABLE:
                pass
            if len(tris):
                parts.append(("mesh", str(prim.GetPath()), pw, tris))
        allv = [p[3].vertices if p[0] == "hair" else p[2] for p in parts]
        if allv:
            stacked = np.concatenate(allv)
            lo, hi = stacked.min(axis=0), stacked.max(axis=0)
        else:
            lo = hi = np.zeros(3)
        self.origin = 0.5 * (lo + hi)
        self.diagonal = float(np.linalg.norm(hi - lo)) or 1.0
        self.n_triangles = 0
        self.scene = rtcore_scene.EmbreeScene()
        self.geom_kind = []
        for geom_id, part in enumerate(parts):
            if part[0] == "hair":
                _, path, h, tube = part
                v, t = tube.vertices, tube.triangles
                self.hair[path] = (h, tube, geom_id)
            else:
                _, path, v, t = part
                pw, tris, nrm, _ = self.meshes[path]
                self.meshes[path] = (pw, tris, nrm, geom_id)
            mesh_construction.TriangleMesh(self.scene, np.ascontiguousarray(v - self.origin, dtype=np.float32),
                                           np.ascontiguousarray(t, dtype=np.int32))
            self.geom_kind.append(part[0])
            self.n_triangles += len(t)
        self._tube_of_geom = {gid: tube for (_, tube, gid) in self.hair.values()}
        self._hair_of_geom = {gid: h for (h, _, gid) in self.hair.values()}
        self._mesh_of_geom = {m[3]: mesh_shading(m[0], m[1], self._mesh_albedo.get(path))
                              for path, m in self.meshes.items() if m[3] >= 0}
        #: Rays still passing through hair from inside after MAX_RECASTS (counted open).
        self.n_unresolved = 0

    @property
    def default_bias(self):
        return DEFAULT_BIAS_FRACTION * self.diagonal

    def own_strand(self, hair_path, curve_index, u):
        """``(geom id, curve, arc position, window)`` arrays for receivers on a
        strand of ``hair_path``, for :meth:`ambient_occlusion`'s ``exclude``."""
        h, tube, gid = self.hair[hair_path]
        curve_index = np.asarray(curve_index, dtype=np.int64)
        u = np.asarray(u, dtype=np.float64)
        s = np.zeros(len(u))
        win = np.zeros(len(u))
        for c in np.unique(curve_index):
            sel = curve_index == c
            if c < 0 or c >= len(tube.ring_u) or tube.ring_u[c] is None:
                win[sel] = -1.0  # not a valid curve here: nothing excluded
                continue
            s[sel] = np.interp(u[sel], tube.ring_u[c], tube.ring_s[c])
            win[sel] = OWN_STRAND_WINDOW_WIDTHS * np.interp(u[sel], tube.ring_u[c], tube.ring_w[c])
        return np.full(len(u), gid), curve_index, s, win

    def strand_tangent(self, hair_path, curve_index, u):
        """Unit tangents of the strands of ``hair_path`` at (curve, u), from the tube's rings."""
        _, tube, _ = self.hair[hair_path]
        curve_index = np.asarray(curve_index, dtype=np.int64)
        u = np.asarray(u, dtype=np.float64)
        out = np.zeros((len(u), 3))
        for c in np.unique(curve_index):
            if c < 0 or c >= len(tube.ring_u) or tube.ring_u[c] is None:
                continue
            sel = curve_index == c
            for j in range(3):
                out[sel, j] = np.interp(u[sel], tube.ring_u[c], tube.ring_t[c][:, j])
        return out

    def _trace(self, org, dirs, tmax, exclude, want_hits=False):
        """Occluded flags for rays (float32 (n, 3) origins relative to
        :attr:`origin`, unit directions).

        A hit on a hair tube from inside it (the ray leaves the tube: it
        started inside a strand, its own or one that interpenetrates it) is
        passed through. ``exclude`` = per-ray (geom, curve, s, window) from
        :meth:`own_strand`: the own strand near the receiver is passed through
        too. Rays are re-cast past such hits up to :data:`MAX_RECASTS` times;
        those still unresolved count as open (:attr:`n_unresolved`).
        """
        n = len(org)
        if not self._tube_of_geom and not want_hits:
            dists = None if tmax is None else np.full(n, tmax, dtype=np.float32)
            hit = self.scene.run(org.astype(np.float32), dirs.astype(np.float32), dists=dists, query="OCCLUDED")
            return hit >= 0
        if want_hits:
            h_gid = np.full(n, -1, dtype=np.int64)
            h_pid = np.zeros(n, dtype=np.int64)
            h_u = np.zeros(n, dtype=np.float32)
            h_v = np.zeros(n, dtype=np.float32)
            h_t = np.zeros(n)
            travelled = np.zeros(n)
        if exclude is not None:
            geom, curve, s, win = exclude
        occluded = np.zeros(n, dtype=bool)
        active = np.arange(n)
        o = org.astype(np.float64)
        remaining = (np.full(n, np.inf) if tmax is None
                     else np.broadcast_to(np.asarray(tmax, dtype=np.float64), (n,)).astype(np.float64))
        eps = 1e-6 * self.diagonal
        for _ in range(MAX_RECASTS + 1):
            if len(active) == 0:
                break
            dist = np.minimum(remaining[active], 3.0e37).astype(np.float32)
            r = self.scene.run(o[active].astype(np.float32), dirs[active].astype(np.float32), dists=dist,
                               query="INTERSECT", output=1)
            gid, pid, tfar = r["geomID"], r["primID"], r["tfar"].astype(np.float64)
            hit = gid >= 0
            ignore = np.zeros(len(active), dtype=bool)
            hit_idx = np.nonzero(hit)[0]
            if len(hit_idx):
                a = active[hit_idx]
                g, p = gid[hit_idx], pid[hit_idx]
                for gval in np.unique(g):
                    tb = self._tube_of_geom.get(int(gval))
                    if tb is None:
                        continue  # a mesh: always an occluder
                    sel = np.nonzero(g == gval)[0]
                    aa, pp = a[sel], p[sel]
                    drop = np.einsum("ij,ij->i", tb.tri_out[pp], dirs[aa]) > 0  # leaving the tube
                    if exclude is not None:
                        near = ((geom[aa] == gval) & (tb.tri_curve[pp] == curve[aa])
                                & (tb.tri_s1[pp] >= s[aa] - win[aa]) & (tb.tri_s0[pp] <= s[aa] + win[aa]))
                        drop |= near
                    ignore[hit_idx[sel[drop]]] = True
            occluded[active[hit & ~ignore]] = True
            if want_hits:
                acc = hit & ~ignore
                aa = active[acc]
                h_gid[aa], h_pid[aa] = gid[acc], pid[acc]
                h_u[aa], h_v[aa] = r["u"][acc], r["v"][acc]
                h_t[aa] = travelled[aa] + tfar[acc]
            nxt = active[ignore]
            step = tfar[ignore] + eps
            o[nxt] = o[nxt] + dirs[nxt] * step[:, None]
            remaining[nxt] = remaining[nxt] - step
            if want_hits:
                travelled[nxt] += step
            active = nxt[remaining[nxt] > 0]
        self.n_unresolved += len(active)
        if want_hits:
            return h_gid, h_pid, h_u, h_v, h_t
        return occluded

    def first_hits(self, origins, directions, per=1, max_distance=None, exclude=None):
        """Closest accepted hits (the pass-through rules of :meth:`_trace`) of
        rays from ``origins`` (relative to :attr:`origin`) along unit
        ``directions``; ``exclude`` per receiver (ray i belongs to receiver
        i // per), from :meth:`own_strand`. A strand hit's normal is the round
        strand's: from the tube's axis (between its two rings) to the hit,
        perpendicular to the axis. Returns :class:`Hits`."""
        o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
        d = np.asarray(directions, dtype=np.float32).reshape(-1, 3)
        n = len(o)
        ex = None
        if exclude is not None:
            ex = tuple(np.repeat(np.asarray(x), per, axis=0) for x in exclude)
        gid, pid, u, v, t = self._trace(o, d, max_distance, ex, want_hits=True)
        hit = gid >= 0
        pos = o + d.astype(np.float64) * t[:, None]
        normal = np.zeros((n, 3))
        albedo = np.zeros((n, 3))
        kind = np.zeros(n, dtype=np.int8)
        for gval in np.unique(gid[hit]):
            sel = np.nonzero(gid == gval)[0]
            pr = pid[sel].astype(np.int64)
            tb = self._tube_of_geom.get(int(gval))
            if tb is not None:
                h = self._hair_of_geom[int(gval)]
                c = tb.tri_curve[pr]
                k = tb.tri_ring[pr]
                a = np.empty((len(sel), 3))
                b = np.empty((len(sel), 3))
                ua = np.empty(len(sel))
                ub = np.empty(len(sel))
                for cc in np.unique(c):
                    m = c == cc
                    a[m] = tb.ring_p[cc][k[m]]
                    b[m] = tb.ring_p[cc][k[m] + 1]
                    ua[m] = tb.ring_u[cc][k[m]]
                    ub[m] = tb.ring_u[cc][k[m] + 1]
                a -= self.origin
                b -= self.origin
                ax = b - a
                l2 = np.maximum(np.einsum("ij,ij->i", ax, ax), 1e-300)
                f = np.clip(np.einsum("ij,ij->i", pos[sel] - a, ax) / l2, 0.0, 1.0)
                radial = pos[sel] - (a + f[:, None] * ax)
                radial -= (np.einsum("ij,ij->i", radial, ax) / l2)[:, None] * ax
                normal[sel] = facing_unit(radial, d[sel])
                albedo[sel] = hair_albedo(h, c, ua + f * (ub - ua))
                kind[sel] = 1
            else:
                fn, valb, tris = self._mesh_of_geom[int(gval)]
                b1, b2 = u[sel].astype(np.float64), v[sel].astype(np.float64)
                tt = tris[pr]
                albedo[sel] = ((1 - b1 - b2)[:, None] * valb[tt[:, 0]] + b1[:, None] * valb[tt[:, 1]]
                               + b2[:, None] * valb[tt[:, 2]])
                normal[sel] = facing_unit(fn[pr], d[sel])
                kind[sel] = 2
        return Hits(hit, pos, normal, albedo, kind)

    def shadow(self, origins, directions, tmax):
        """Unoccluded flags of shadow rays (origins relative to :attr:`origin`;
        ``tmax`` per ray), hits leaving a strand passed through."""
        o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
        d = np.asarray(directions, dtype=np.float32).reshape(-1, 3)
        tm = np.broadcast_to(np.asarray(tmax, dtype=np.float64), (len(o),))
        out = np.ones(len(o), dtype=bool)
        live = np.nonzero(tm > 0)[0]
        if len(live):
            out[live] = ~self._trace(o[live], d[live], tm[live], None)
        return out

    def ambient_occlusion(self, points, normals, n_rays, seed=0, bias=None, max_distance=None,
                          stream_ids=None, exclude=None, reference=None):
        """Cosine-weighted AO at ``points`` (world, (N, 3)) about unit ``normals``.

        Rays start at ``point + bias · normal`` (``bias`` default
        :attr:`default_bias`), ``n_rays`` per point, directions from a hash of
        (seed, stream id, ray index) (``stream_ids`` default 0..N-1), and
        reach ``max_distance`` (default: unlimited). ``exclude``: from
        :meth:`own_strand`, the receivers' own strand near them is ignored.
        ``reference``: (N, 3) directions that fix each point's azimuth (e.g. the
        strand tangent, :meth:`strand_tangent`; a mesh edge, :func:`vertex_edge`),
        so the same point gets the same rays relative to the geometry on every frame.

        Returns ``(ao, stderr)``: occluded fraction in [0, 1] and its standard
        error ``sqrt(ao (1 - ao) / n_rays)``. A zero normal gives NaN.
        """
        p, nrm, valid, k, sid = ao_inputs(points, normals, n_rays, stream_ids)
        n_pts = len(p)
        if bias is None:
            bias = self.default_bias
        hits = np.zeros(n_pts, dtype=np.int64)
        per_batch = max(1, RAY_BATCH // k)
        for a in range(0, n_pts, per_batch):
            b = min(n_pts, a + per_batch)
            u1, u2 = uniform_pairs(sid[a:b], k, seed)
            ref = None if reference is None else np.asarray(reference, dtype=np.float64).reshape(-1, 3)[a:b]
            d = cosine_directions(nrm[a:b], u1, u2, ref).reshape(-1, 3)
            o = np.repeat(p[a:b] - self.origin + bias * nrm[a:b], k, axis=0)
            ex = None
            if exclude is not None:
                ex = tuple(np.repeat(np.asarray(x)[a:b], k, axis=0) for x in exclude)
            occ = self._trace(o, d, max_distance, ex)
            hits[a:b] = occ.reshape(b - a, k).sum(axis=1)
        ao = hits / k
        stderr = np.sqrt(ao * (1 - ao) / k)
        ao = np.where(valid, ao, np.nan)
        stderr = np.where(valid, stderr, np.nan)
        return ao, stderr


def ao_inputs(points, normals, n_rays, stream_ids=None):
    """The arguments of an ``ambient_occlusion`` call as both truths use them:
    points and unit normals as float64 rows (a zero normal replaced by +z and
    marked in ``valid``), the ray count (positive, else ``ValueError``) and the
    per-point ray stream ids (the point's index unless given)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    nrm = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    length = np.linalg.norm(nrm, axis=1)
    valid = length > 1e-12
    nrm = np.where(valid[:, None], nrm / np.where(valid, length, 1)[:, None], np.array([0, 0, 1.0]))
    k = int(n_rays)
    if k <= 0:
        raise ValueError("n_rays must be positive")
    sid = np.arange(len(p), dtype=np.uint64) if stream_ids is None else np.asarray(stream_ids, dtype=np.uint64)
    return p, nrm, valid, k, sid


def ambient_occlusion(scene: GroundTruthScene, points, normals, n_rays, seed=0, bias=None, max_distance=None, **kw):
    """Module-level form of :meth:`GroundTruthScene.ambient_occlusion`."""
    return scene.ambient_occlusion(points, normals, n_rays, seed=seed, bias=bias, max_distance=max_distance, **kw)
