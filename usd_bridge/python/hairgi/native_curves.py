"""Ground truth with Embree's native round curves (``hairgi verify --truth native``).

The same scene, rays and rules as :mod:`hairgi.groundtruth`, with every hair
curve as an Embree round curve of its own basis (linear, Bézier, B-spline,
Catmull-Rom; pinned ends with their phantom points; periodic curves wrapped;
radius per CV from the widths) instead of a triangulated tube. It builds and
traces at production size, where tubes cannot be built (≈ 190M triangles for
12M CVs).

The tracer is a small C file beside this module, ``native_curves.c``, compiled
on first use with a C compiler (``$CC``, default ``cc``; OpenMP) into a
per-user cache directory (``$HAIRGI_CACHE_DIR``, else
``$XDG_CACHE_HOME/hairgi``, else ``~/.cache/hairgi``), named by the hash of the
sources and the command, built in a temporary file and renamed into place.
Against which Embree (``$HAIRGI_NATIVE_EMBREE``):

- ``embreex`` (tried first by default): the Embree 4 library the ``embreex``
  wheel ships (``embreex.libs/libembree4-*.so.4``, in every ``make`` venv:
  requirements.txt pins embreex), with the declarations of
  ``native_curves_embree4.h`` (the wheel has no headers) and the library's
  directory as the run path; nothing to install by hand;
- ``system``: Debian's ``libembree-dev`` (Embree 3.13, ``-lembree3``), the
  fallback;
- ``auto`` (the default): ``embreex``, else ``system``; the error names both
  reasons when neither builds.

``$HAIRGI_NATIVE_LIB`` names an already built library instead.

Rules shared with the tubes (``docs/verify.md``):

- rays: the same cosine directions per (stream id, ray index), the same frame
  reference, origin ``point + bias · normal``, float32 relative to the scene's
  bounding-box centre;
- a hit where the ray leaves a curve (geometric normal · direction > 0) passes
  through;
- the receiver's own strand passes through on the ring intervals of
  :func:`hairgi.groundtruth.strand_rings` that the tubes' window
  (``OWN_STRAND_WINDOW_WIDTHS`` local widths of arc length either side)
  overlaps: the same intervals whose triangles the tubes pass through.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
import time as _time
from pathlib import Path

import numpy as np
from pxr import Usd

from . import groundtruth as gt

SOURCE = Path(__file__).with_name("native_curves.c")
#: The Embree 4 declarations native_curves.c includes with -DHG_EMBREE4.
HEADER = Path(__file__).with_name("native_curves_embree4.h")
#: ``$HAIRGI_NATIVE_EMBREE``: which Embree the tracer is built against.
EMBREES = ("auto", "embreex", "system")
KINDS = {"linear": 0, "bezier": 1, "bspline": 2, "catmullRom": 3}
#: Rays per call into the tracer (memory: ~30 bytes per ray).
RAY_BATCH = 1 << 22


class NativeUnavailable(ImportError):
    """The native tracer cannot be built or loaded; the message says why, in one line."""


def cache_dir() -> Path:
    d = os.environ.get("HAIRGI_CACHE_DIR")
    if d:
        return Path(d)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "hairgi"


def embreex_library() -> Path | None:
    """The Embree 4 shared library inside the installed ``embreex`` wheel
    (``embreex.libs/libembree4*.so*`` beside the package), or None."""
    import importlib.util

    try:
        spec = importlib.util.find_spec("embreex")  # finds it without importing it
    except (ImportError, ValueError):
        return None
    if spec is None or not spec.submodule_search_locations:
        return None
    for loc in spec.submodule_search_locations:
        libs = sorted(Path(loc).parent.glob("embreex.libs/libembree4*.so*"))
        if libs:
            return libs[0]
    return None


def _embree_choice():
    e = (os.environ.get("HAIRGI_NATIVE_EMBREE") or "auto").strip().lower()
    if e not in EMBREES:
        raise NativeUnavailable(f"HAIRGI_NATIVE_EMBREE={e}: expected one of {', '.join(EMBREES)}")
    return e


def _candidates():
    """``(name, command builder, why not)`` per Embree to try, in order: a
    builder ``out -> argv`` or None with the reason it cannot be tried."""
    choice = _embree_choice()
    out = []
    if choice in ("auto", "embreex"):
        lib = embreex_library()
        if lib is None:
            out.append(("embreex", None, "the embreex wheel (its Embree 4 library) is not installed"))
        else:
            out.append(("embreex", lambda o, lib=lib: [_cc(), "-O2", "-fPIC", "-shared", "-fopenmp", "-DHG_EMBREE4", str(SOURCE),
                                                         str(lib), f"-Wl,-rpath,{lib.parent}", "-o", str(o)], None))
    if choice in ("auto", "system"):
        out.append(("system", lambda o: [_cc(), "-O2", "-fPIC", "-shared", "-fopenmp", str(SOURCE), "-lembree3", "-o", str(o)],
                    None))
    return out


def _cc():
    return os.environ.get("CC") or "cc"


def _path_for(command) -> Path:
    key = hashlib.sha256(SOURCE.read_bytes() + b"\0" + HEADER.read_bytes() + b"\0"
                         + "\0".join(command("")).encode()).hexdigest()[:16]
    return cache_dir() / f"native_curves-{key}.so"


def library_path() -> Path:
    """Where the compiled tracer is cached for the first Embree that can be
    tried (:func:`_candidates`): keyed by the sources and the command."""
    for _, command, _why in _candidates():
        if command is not None:
            return _path_for(command)
    raise NativeUnavailable("no Embree to build the tracer against")


def _first_error(text):
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    for ln in lines:
        if "error" in ln.lower() or "cannot find" in ln.lower():
            return ln
    return lines[0] if lines else "no output"


def _build(lib: Path, command, name):
    cc = _cc()
    if shutil.which(cc) is None:
        raise NativeUnavailable(f"no C compiler ({cc}) to build {SOURCE.name}")
    try:
        lib.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
        fd, tmp = tempfile.mkstemp(prefix=lib.name + ".", suffix=".tmp", dir=lib.parent)
        os.close(fd)
    except OSError as exc:
        raise NativeUnavailable(f"cache directory {lib.parent}: {exc.strerror or exc}") from None
    try:
        r = subprocess.run(command(tmp), capture_output=True, text=True)
        if r.returncode != 0:
            hint = ("against the embreex wheel's Embree 4" if name == "embreex"
                    else "against Embree 3 (apt-get install libembree-dev)")
            raise NativeUnavailable(f"{cc} could not build {SOURCE.name} {hint}: {_first_error(r.stderr)}")
        os.replace(tmp, lib)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


_LIB = None
#: Why loading failed, per (library given, compiler, cache directory): tried once.
_FAILED = {}


def load():
    """The tracer as a ``ctypes.CDLL`` (built into the cache on first use).
    Raises :class:`NativeUnavailable` (a failure is remembered for the process)."""
    global _LIB
    if _LIB is not None:
        return _LIB
    key = (os.environ.get("HAIRGI_NATIVE_LIB"), os.environ.get("CC"), str(cache_dir()),
           os.environ.get("HAIRGI_NATIVE_EMBREE"))
    if key in _FAILED:
        raise NativeUnavailable(_FAILED[key])
    try:
        _LIB = _load()
    except NativeUnavailable as exc:
        _FAILED[key] = str(exc)
        raise
    return _LIB


def _load():
    given = os.environ.get("HAIRGI_NATIVE_LIB")
    if given:
        return _open(Path(given), f"HAIRGI_NATIVE_LIB={given}", "given")
    for f in (SOURCE, HEADER):
        if not f.exists():
            raise NativeUnavailable(f"{f} is missing from the installed package")
    if shutil.which(_cc()) is None:
        raise NativeUnavailable(f"no C compiler ({_cc()}) to build {SOURCE.name}")
    reasons = []
    for name, command, why in _candidates():
        if command is None:
            reasons.append(f"{name}: {why}")
            continue
        lib = _path_for(command)
        try:
            if not lib.exists():
                _build(lib, command, name)
            return _open(lib, str(lib), name)
        except NativeUnavailable as exc:
            reasons.append(f"{name}: {exc}")
    raise NativeUnavailable("; ".join(reasons) if reasons else "no Embree to build the tracer against")


def _open(lib, where, name):
    try:
        so = ctypes.CDLL(str(lib))
    except OSError as exc:
        raise NativeUnavailable(f"{where}: cannot load it ({exc})") from None
    p, i, lg, d = ctypes.c_void_p, ctypes.c_int, ctypes.c_long, ctypes.c_double
    try:
        so.hg_embree_version.restype = lg
        so.hg_scene_new.restype = p
        so.hg_add_curves.argtypes = [p, i, p, lg, p, lg, i]
        so.hg_add_curves.restype = i
        so.hg_add_mesh.argtypes = [p, p, lg, p, lg]
        so.hg_add_mesh.restype = i
        so.hg_commit.argtypes = [p, i]
        so.hg_commit.restype = d
        so.hg_occluded.argtypes = [p, lg, lg, p, p, ctypes.c_float, p, p, p, p, i]
        so.hg_occluded.restype = d
        so.hg_intersect.argtypes = [p, lg, lg, p, p, ctypes.c_float, p, p, p, p, p, p, p, i]
        so.hg_intersect.restype = d
        so.hg_occluded_each.argtypes = [p, lg, p, p, p, p, i]
        so.hg_occluded_each.restype = d
        so.hg_scene_free.argtypes = [p]
    except AttributeError as exc:
        raise NativeUnavailable(f"{lib}: not the hairgi tracer ({exc})") from None
    v = int(so.hg_embree_version())
    if v < 0:
        raise NativeUnavailable("Embree: rtcNewDevice failed")
    so.embree_version = f"{v // 10000}.{v // 100 % 100}.{v % 100}"
    so.embree_source = name  # "embreex", "system" or "given"
    so.library = str(lib)
    return so


def _ptr(a):
    return None if a is None else a.ctypes.data_as(ctypes.c_void_p)


def _layout(h: gt.HairCurvesWorld, c: int):
    """Curve ``c``'s Embree vertices (x, y, z, radius; world, float64) and the
    first vertex of each segment: segment k's 2 or 4 vertices are consecutive
    from there (phantom points added for pinned curves, the first CVs repeated
    at the end of periodic ones). Varying widths: each segment its own vertices,
    at the width of its middle."""
    cv = h.cvs_world[c]
    n = len(cv)
    segs = gt.n_segments(h.ctype, h.basis, h.wrap, n)
    step = gt.vstep(h.ctype, h.basis)
    per = 2 if h.ctype == "linear" else 4
    kind, wv = h.widths[c]
    phantom = gt.has_phantoms(h.ctype, h.basis, h.wrap)

    def extend(a):
        if phantom:
            return gt._with_phantoms(a)
        if h.wrap == "periodic":
            return np.concatenate([a, a[:per - 1]])
        return a

    if kind == "const" or len(wv) == 1:
        xyz = extend(cv)
        r = np.full(len(xyz), 0.5 * max(float(wv[0]), 0.0))
    elif kind == "vertex" and len(wv) == n:
        xyz = extend(cv)
        r = 0.5 * np.maximum(extend(np.asarray(wv, dtype=np.float64)), 0.0)
    else:
        idx = gt.segment_cv_indices(h.ctype, h.basis, h.wrap, n)
        ext = gt._with_phantoms(cv) if phantom else cv
        xyz = ext[idx + (1 if phantom else 0)].reshape(-1, 3)
        um = (np.arange(segs) + 0.5) / segs
        r = np.repeat(0.5 * gt.eval_width(h.ctype, h.basis, h.wrap, h.widths[c], um), per)
        return np.concatenate([xyz, r[:, None]], axis=1), np.arange(segs) * per
    return np.concatenate([xyz, r[:, None]], axis=1), np.arange(segs) * step


class NativeCurvesScene:
    """Every visible hair curve (Embree round curves) and mesh (triangles) of a
    stage at one time: the interface of :class:`hairgi.groundtruth.GroundTruthScene`
    that ``hairgi verify`` uses."""

    backend = "native"

    def __init__(self, stage, time=None, *, rings_per_segment=gt.DEFAULT_RINGS_PER_SEGMENT, compact=True):
        """``compact``: the BVH built with ``RTC_SCENE_FLAG_COMPACT`` (2/3 of the
        memory at production size, fewer rays per second: right for a ground
        truth that traces a few hundred thousand rays per scene)."""
        self.lib = load()
        if time is None:
            time = Usd.TimeCode.Default()
        elif not isinstance(time, Usd.TimeCode):
            time = Usd.TimeCode(float(time))
        self.time = time
        self.rings_per_segment = int(rings_per_segment)
        curve_prims, mesh_prims = gt.visible_prims(stage, time)
        self.skipped = []
        hairs = []
        for prim in curve_prims:
            try:
                h = gt.read_hair(prim, time)
            except gt._UNREADABLE as exc:
                self.skipped.append((str(prim.GetPath()), type(exc).__name__))
                continue
            if h is not None:
                hairs.append(h)
        self.meshes = {}  # path -> (points, tris, normals, geom id)
        self._mesh_albedo = {}  # path -> per-vertex albedo (the bake's rule)
        for prim in mesh_prims:
            try:
                self.meshes[str(prim.GetPath())] = tuple(gt.read_mesh_world(prim, time)) + (-1,)
                self._mesh_albedo[str(prim.GetPath())] = gt.mesh_vertex_albedo(prim, time)
            except gt._UNREADABLE as exc:
                self.skipped.append((str(prim.GetPath()), type(exc).__name__))
        lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
        for h in hairs:
            for cv in h.cvs_world:
                if cv is not None:
                    lo, hi = np.minimum(lo, cv.min(axis=0)), np.maximum(hi, cv.max(axis=0))
        for pw, tris, _, _ in self.meshes.values():
            if len(tris):
                lo, hi = np.minimum(lo, pw.min(axis=0)), np.maximum(hi, pw.max(axis=0))
        if not np.all(np.isfinite(lo)):
            lo = hi = np.zeros(3)
        self.origin = 0.5 * (lo + hi)
        self.diagonal = float(np.linalg.norm(hi - lo)) or 1.0
        self.scene = self.lib.hg_scene_new()
        if not self.scene:
            raise NativeUnavailable("Embree: rtcNewDevice failed")
        self.hair = {}  # path -> (HairCurvesWorld, geom id, first segment of each curve, rings per segment)
        self._hair_of_geom = {}  # geom id -> (HairCurvesWorld, first segment of each curve)
        self._mesh_of_geom = {}  # geom id -> (unit face normals, vertex albedo, triangles)
        self.n_segments = 0
        self.n_triangles = 0
        self._rings = {}
        try:
            for h in hairs:
                self._add_hair(h)
            for path, (pw, tris, nrm, _) in list(self.meshes.items()):
                if len(tris) == 0:
                    continue
                v = np.ascontiguousarray(pw - self.origin, dtype=np.float32)
                t = np.ascontiguousarray(tris, dtype=np.uint32)
                gid = self.lib.hg_add_mesh(self.scene, _ptr(v), len(v), _ptr(t), len(t))
                if gid < 0:
                    raise MemoryError(f"Embree could not create the triangles of {path}")
                self.meshes[path] = (pw, tris, nrm, gid)
                self._mesh_of_geom[gid] = gt.mesh_shading(pw, tris, self._mesh_albedo.get(path))
                self.n_triangles += len(t)
            cpu = _time.process_time()
            self.build_seconds = float(self.lib.hg_commit(self.scene, 1 if compact else 0))
            #: CPU seconds of the BVH build, every thread (the process's, over the call).
            self.build_cpu_seconds = _time.process_time() - cpu
            if self.build_seconds < 0:
                raise MemoryError("Embree could not build the scene")
        except BaseException:
            self.close()
            raise
        self.trace_seconds = 0.0
        self.trace_cpu_seconds = 0.0
        self.n_rays = 0
        #: Kept for the interface of GroundTruthScene (the filter never gives up).
        self.n_unresolved = 0

    def _add_hair(self, h):
        rings = 1 if h.ctype == "linear" else self.rings_per_segment
        verts, firsts = [], []
        seg_start = np.zeros(len(h.cvs_world) + 1, dtype=np.int64)
        n_v = n_s = 0
        shift = np.append(self.origin, 0.0)
        for c, cv in enumerate(h.cvs_world):
            if cv is not None:
                v, first = _layout(h, c)
                verts.append((v - shift).astype(np.float32))
                firsts.append(first + n_v)
                n_v += len(v)
                n_s += len(first)
            seg_start[c + 1] = n_s
        if n_s == 0:
            return
        if n_v >= 1 << 32:
            raise MemoryError(f"{h.path}: {n_v} curve vertices exceed Embree's 32-bit indices")
        v = np.ascontiguousarray(np.concatenate(verts))
        del verts
        first = np.ascontiguousarray(np.concatenate(firsts), dtype=np.uint32)
        gid = self.lib.hg_add_curves(self.scene, KINDS["linear" if h.ctype == "linear" else h.basis], _ptr(v), len(v),
                                     _ptr(first), len(first), rings)
        if gid < 0:
            raise MemoryError(f"Embree could not create the curves of {h.path}")
        self.hair[h.path] = (h, gid, seg_start, rings)
        self._hair_of_geom[gid] = (h, seg_start)
        self.n_segments += n_s

    @property
    def default_bias(self):
        return gt.DEFAULT_BIAS_FRACTION * self.diagonal

    def _curve_rings(self, path, c):
        """(u, arc length, diameter, unit tangent) at the rings of curve ``c``, or None."""
        key = (path, int(c))
        if key not in self._rings:
            h = self.hair[path][0]
            if not (0 <= c < len(h.cvs_world)) or h.cvs_world[c] is None:
                self._rings[key] = None
            else:
                u, pos, wid, tan = gt.strand_rings(h, [int(c)], self.rings_per_segment)
                self._rings[key] = (u, gt.ring_arc_lengths(pos)[0], wid[0], tan[0])
        return self._rings[key]

    def own_strand(self, hair_path, curve_index, u):
        """``(geom id, first, last ring interval)`` per receiver on a strand of
        ``hair_path``, for :meth:`ambient_occlusion`'s ``exclude``: the ring
        intervals that the window of ``OWN_STRAND_WINDOW_WIDTHS`` local widths
        of arc length either side of the receiver overlaps."""
        _, gid, seg_start, rings = self.hair[hair_path]
        ci = np.asarray(curve_index, dtype=np.int64)
        u = np.asarray(u, dtype=np.float64)
        geom = np.full(len(u), -1, dtype=np.int32)
        lo = np.zeros(len(u), dtype=np.int64)
        hi = np.full(len(u), -1, dtype=np.int64)
        for c in np.unique(ci):
            r = self._curve_rings(hair_path, c)
            if r is None:
                continue
            ru, rs, rw, _ = r
            sel = ci == c
            s = np.interp(u[sel], ru, rs)
            win = gt.OWN_STRAND_WINDOW_WIDTHS * np.interp(u[sel], ru, rw)
            # Interval k spans [rs[k], rs[k+1]]; it is excluded when it overlaps [s - win, s + win].
            k0 = np.searchsorted(rs[1:], s - win, side="left")
            k1 = np.searchsorted(rs[:-1], s + win, side="right") - 1
            geom[sel] = gid
            lo[sel] = seg_start[c] * rings + k0
            hi[sel] = seg_start[c] * rings + k1
        return geom, lo, hi

    def strand_tangent(self, hair_path, curve_index, u):
        """Unit tangents at (curve, u), interpolated between the rings as the tubes do."""
        ci = np.asarray(curve_index, dtype=np.int64)
        u = np.asarray(u, dtype=np.float64)
        out = np.zeros((len(u), 3))
        for c in np.unique(ci):
            r = self._curve_rings(hair_path, c)
            if r is None:
                continue
            sel = ci == c
            for j in range(3):
                out[sel, j] = np.interp(u[sel], r[0], r[3][:, j])
        return out

    def occluded(self, origins, directions, max_distance=None, exclude=None):
        """Occluded flags of single rays: world-space ``origins`` (N, 3), unit
        ``directions`` (N, 3), ``exclude`` per ray from :meth:`own_strand`."""
        o = np.ascontiguousarray(np.asarray(origins, dtype=np.float64).reshape(-1, 3) - self.origin, dtype=np.float32)
        d = np.ascontiguousarray(np.asarray(directions, dtype=np.float64).reshape(-1, 3), dtype=np.float32)
        own = [None, None, None] if exclude is None else [
            np.ascontiguousarray(x, dtype=t) for x, t in zip(exclude, (np.int32, np.int64, np.int64))]
        out = np.zeros(len(o), dtype=np.uint8)
        tfar = 3.0e37 if max_distance is None else min(float(max_distance), 3.0e37)
        self.lib.hg_occluded(self.scene, len(o), 1, _ptr(o), _ptr(d), tfar, *(_ptr(x) for x in own), _ptr(out), 0)
        return out.astype(bool)

    def first_hits(self, origins, directions, per=1, max_distance=None, exclude=None):
        """Closest accepted hits of rays (origins relative to :attr:`origin`,
        float32 (N, 3); unit directions), the pass-through rules of
        :meth:`occluded`; ``exclude`` per receiver (ray i belongs to receiver
        i // per). Returns :class:`hairgi.groundtruth.Hits`."""
        o = np.ascontiguousarray(origins, dtype=np.float32).reshape(-1, 3)
        d = np.ascontiguousarray(directions, dtype=np.float32).reshape(-1, 3)
        n = len(o)
        own = [None, None, None] if exclude is None else [
            np.ascontiguousarray(x, dtype=t) for x, t in zip(exclude, (np.int32, np.int64, np.int64))]
        geom = np.empty(n, dtype=np.int32)
        prim = np.empty(n, dtype=np.uint32)
        uvt = np.empty((n, 3), dtype=np.float32)
        ng = np.empty((n, 3), dtype=np.float32)
        tfar = 3.0e37 if max_distance is None else min(float(max_distance), 3.0e37)
        cpu = _time.process_time()
        self.trace_seconds += float(self.lib.hg_intersect(self.scene, n, int(per), _ptr(o), _ptr(d), tfar,
                                                          *(_ptr(x) for x in own), _ptr(geom), _ptr(prim),
                                                          _ptr(uvt), _ptr(ng), 0))
        self.trace_cpu_seconds += _time.process_time() - cpu
        self.n_rays += n
        hit = geom >= 0
        pos = o.astype(np.float64) + d.astype(np.float64) * uvt[:, 2:3].astype(np.float64)
        normal = np.zeros((n, 3))
        albedo = np.zeros((n, 3))
        kind = np.zeros(n, dtype=np.int8)  # 0 none, 1 hair, 2 mesh
        for gval in np.unique(geom[hit]):
            sel = np.nonzero(geom == gval)[0]
            if int(gval) in self._hair_of_geom:
                h, seg_start = self._hair_of_geom[int(gval)]
                pr = prim[sel].astype(np.int64)
                c = np.searchsorted(seg_start, pr, side="right") - 1
                segs = seg_start[c + 1] - seg_start[c]
                u_curve = (pr - seg_start[c] + uvt[sel, 0].astype(np.float64)) / np.maximum(segs, 1)
                albedo[sel] = gt.hair_albedo(h, c, u_curve)
                nn = ng[sel].astype(np.float64)
                kind[sel] = 1
            else:
                fn, valb, tris = self._mesh_of_geom[int(gval)]
                pr = prim[sel].astype(np.int64)
                nn = fn[pr]
                b1, b2 = uvt[sel, 0].astype(np.float64), uvt[sel, 1].astype(np.float64)
                t = tris[pr]
                albedo[sel] = ((1 - b1 - b2)[:, None] * valb[t[:, 0]] + b1[:, None] * valb[t[:, 1]]
                               + b2[:, None] * valb[t[:, 2]])
                kind[sel] = 2
            normal[sel] = gt.facing_unit(nn, d[sel])
        return gt.Hits(hit, pos, normal, albedo, kind)

    def shadow(self, origins, directions, tmax):
        """Unoccluded flags of shadow rays (origins relative to :attr:`origin`;
        ``tmax`` per ray), hits leaving a curve passed through."""
        o = np.ascontiguousarray(origins, dtype=np.float32).reshape(-1, 3)
        d = np.ascontiguousarray(directions, dtype=np.float32).reshape(-1, 3)
        tm = np.broadcast_to(np.asarray(tmax, dtype=np.float64), (len(o),))
        tf = np.ascontiguousarray(np.clip(np.where(np.isfinite(tm), tm, 3.0e37), -1.0, 3.0e37), dtype=np.float32)
        out = np.zeros(len(o), dtype=np.uint8)
        self.trace_seconds += float(self.lib.hg_occluded_each(self.scene, len(o), _ptr(o), _ptr(d), _ptr(tf), _ptr(out), 0))
        self.n_rays += len(o)
        return out == 0

    def ambient_occlusion(self, points, normals, n_rays, seed=0, bias=None, max_distance=None,
                          stream_ids=None, exclude=None, reference=None):
        """As :meth:`hairgi.groundtruth.GroundTruthScene.ambient_occlusion` (the
        same rays), with ``exclude`` from :meth:`own_strand`."""
        p, nrm, valid, k, sid = gt.ao_inputs(points, normals, n_rays, stream_ids)
        n_pts = len(p)
        if bias is None:
            bias = self.default_bias
        tfar = 3.0e37 if max_distance is None else min(float(max_distance), 3.0e37)
        hits = np.zeros(n_pts, dtype=np.int64)
        per_batch = max(1, RAY_BATCH // k)
        for a in range(0, n_pts, per_batch):
            b = min(n_pts, a + per_batch)
            u1, u2 = gt.uniform_pairs(sid[a:b], k, seed)
            ref = None if reference is None else np.asarray(reference, dtype=np.float64).reshape(-1, 3)[a:b]
            d = np.ascontiguousarray(gt.cosine_directions(nrm[a:b], u1, u2, ref).reshape(-1, 3), dtype=np.float32)
            o = np.ascontiguousarray(np.repeat(p[a:b] - self.origin + bias * nrm[a:b], k, axis=0), dtype=np.float32)
            own = [None, None, None]
            if exclude is not None:
                own = [np.ascontiguousarray(np.asarray(x)[a:b], dtype=t)
                       for x, t in zip(exclude, (np.int32, np.int64, np.int64))]
            out = np.zeros(len(o), dtype=np.uint8)
            cpu = _time.process_time()
            self.trace_seconds += float(self.lib.hg_occluded(self.scene, len(o), k, _ptr(o), _ptr(d), tfar,
                                                             *(_ptr(x) for x in own), _ptr(out), 0))
            self.trace_cpu_seconds += _time.process_time() - cpu
            self.n_rays += len(o)
            hits[a:b] = out.reshape(b - a, k).sum(axis=1, dtype=np.int64)
        ao = hits / k
        stderr = np.sqrt(ao * (1 - ao) / k)
        return np.where(valid, ao, np.nan), np.where(valid, stderr, np.nan)

    def close(self):
        if getattr(self, "scene", None):
            self.lib.hg_scene_free(self.scene)
            self.scene = None

    def __del__(self):
        self.close()
