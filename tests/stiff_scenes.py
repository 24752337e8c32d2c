#!/usr/bin/env python
"""Stiff and extreme scenes for hairgi: small USD layers, one edge case per file.

    python tests/stiff_scenes.py OUTDIR        # writes every scene below into OUTDIR

Each ``write_<name>(folder)`` builds one scene with usd-core into ``folder`` and
returns its path; ``SCENES`` maps the names to the writers and ``tests/test_stiff.py``
bakes each one through the ``hairgi bake`` CLI. The layers are centimetres,
Y up, with a defaultPrim and a layer ``doc`` saying what they hold (the stage
and curve helpers are those of ``tests/fixtures/make_fixtures.py``).
Deterministic: fixed seeds, CVs rounded to 0.001.

Constants the tests need (curve counts, which curves are bad, ids, offsets) are
module-level names here, so that the scene and its checks cannot drift apart.
"""

from __future__ import annotations

import os
import sys

import numpy as np
from pxr import Sdf, Usd, UsdGeom, Vt

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "fixtures"))
import make_fixtures as mf  # noqa: E402  (stage, curve and mesh helpers)

# ---------------------------------------------------------------- degenerate
DEGENERATE_N = 12
DEGENERATE_ZERO = (3, 7)         # every CV of the curve at one point
DEGENERATE_REPEATED = 5          # CVs 2, 3, 4 coincide (a triple CV: a cusp)
ALLZERO_N = 3                    # /World/AllZero: every curve zero-length

# ---------------------------------------------------------------- few CVs
FEW_LINEAR_COUNTS = [2, 1, 2, 3]          # linear nonperiodic: curve 1 invalid
FEW_CUBIC_COUNTS = [1, 2, 3, 4, 5]        # cubic bspline nonperiodic: 0, 1, 2 invalid
FEW_PINNED_COUNTS = [2, 2]                # cubic bspline pinned: both valid
FEW_BEZIER_COUNTS = [4, 5, 7]             # cubic bezier nonperiodic: 1 invalid (4 + 3k)
FEW_INVALID = {"/World/Linear": [1], "/World/Cubic": [0, 1, 2], "/World/Pinned": [],
               "/World/Bezier": [1]}

# ---------------------------------------------------------------- NaN / inf
NAN_N = 30
NAN_BAD = 14                     # the one curve with a NaN and an +inf CV (mid-grid, short)
NAN_IDS = [1000 + 7 * i for i in range(NAN_N)]   # primvars:id, uniform: curve identity
NAN_FAR_CV = (1e30, 1e30, 1e30)  # a finite but far CV of the bad curve

# ---------------------------------------------------------------- offset / scale
OFFSET = (1e5, 1e5, 1e5)
SCALE = 1e-4

# ---------------------------------------------------------------- inside / touching
INSIDE_SPHERE_R = 5.0
INSIDE_N = 6
TOUCH_N = 6

# ---------------------------------------------------------------- dense clump
CLUMP_CURVES = 100
CLUMP_CVS = 100                  # 100 x 100 = 10,000 CVs
CLUMP_BALL_R = 0.4               # every CV within 0.4 of the centre: diameter 0.8 < R
CLUMP_R = 1.0                    # the filter radius the test passes (--radius)
CLUMP_CENTRE = (0.0, 2.0, 0.0)

# ---------------------------------------------------------------- widths
HUGE_WIDTH = 1000.0              # 100 x the length of the strands
WIDTH_PRIMS = ("Constant", "Uniform", "Varying", "Vertex", "FaceVarying", "Single")
WIDTH_COUNTS = [7, 7, 7]         # cubic bspline nonperiodic: 4 segments per curve
DEFAULT_WIDTH = 0.01             # bake.default_width (src/bake.rs)

# ---------------------------------------------------------------- wraps
WRAP_BASES = [  # (name, type, basis, wrap, counts)
    ("Linear_Periodic", "linear", "bspline", "periodic", [5, 8]),
    ("Linear_Pinned", "linear", "bspline", "pinned", [2, 6]),
    ("Bezier_Periodic", "cubic", "bezier", "periodic", [6, 9]),
    ("Bezier_Pinned", "cubic", "bezier", "pinned", [4, 7]),
    ("Bspline_Periodic", "cubic", "bspline", "periodic", [4, 7]),
    ("Bspline_Pinned", "cubic", "bspline", "pinned", [3, 6]),
    ("CatmullRom_Periodic", "cubic", "catmullRom", "periodic", [4, 7]),
    ("CatmullRom_Pinned", "cubic", "catmullRom", "pinned", [3, 6]),
]


def _save(stage, folder, name):
    path = os.path.join(folder, name)
    stage.GetRootLayer().Export(path)
    return path


def _strands(rng, n, origin, n_cvs=6, length=4.0, spread=3.0):
    """n gentle waves hanging down from points scattered around origin."""
    pts = []
    for _ in range(n):
        o = np.asarray(origin, float) + rng.uniform(-spread, spread, 3) * (1, 0.1, 1)
        pts.append(mf.open_curve(n_cvs, o, length * rng.uniform(0.8, 1.0), 0.3, rng.uniform(0, 6.3)))
    return np.stack(pts)  # (n, n_cvs, 3)


# --------------------------------------------------------------------------


def write_degenerate(folder):
    """Zero-length curves and coincident CVs among good curves."""
    st = mf.new_stage(
        "hairgi stiff scene: /World/Hair, %d cubic bspline curves of 6 CVs on a 2-unit grid; "
        "curves %s have all 6 CVs at one point (zero length), curve %d has CVs 2-4 coincident "
        "(a triple CV, a cusp). /World/AllZero: %d curves, all zero-length. No mesh, no camera."
        % (DEGENERATE_N, list(DEGENERATE_ZERO), DEGENERATE_REPEATED, ALLZERO_N))
    pts = []
    for i in range(DEGENERATE_N):
        org = (2.0 * (i % 4), 0.0, 2.0 * (i // 4))
        c = mf.open_curve(6, org, 4.0, 0.3, 0.4 * i)
        if i in DEGENERATE_ZERO:
            c[:] = c[0]
        if i == DEGENERATE_REPEATED:
            c[3] = c[2]
            c[4] = c[2]
        pts.append(c)
    mf.curves(st, "/World/Hair", [6] * DEGENERATE_N, np.concatenate(pts),
              widths=[0.02], widths_interp="constant")
    zero = np.concatenate([np.repeat([[10.0 + j, 0.0, 0.0]], 5, axis=0) for j in range(ALLZERO_N)])
    mf.curves(st, "/World/AllZero", [5] * ALLZERO_N, zero, widths=[0.02], widths_interp="constant")
    return _save(st, folder, "degenerate.usda")


def write_few_cvs(folder):
    """Curves with 1, 2 or 3 CVs, valid or not per type/basis/wrap."""
    st = mf.new_stage(
        "hairgi stiff scene: curves with too few CVs. /World/Linear linear nonperiodic counts %s "
        "(the 1-CV curve is invalid); /World/Cubic cubic bspline nonperiodic counts %s (1, 2, 3 "
        "CVs invalid); /World/Pinned cubic bspline pinned counts %s (valid: pinned needs 2); "
        "/World/Bezier cubic bezier nonperiodic counts %s (5 is not 4 + 3k)."
        % (FEW_LINEAR_COUNTS, FEW_CUBIC_COUNTS, FEW_PINNED_COUNTS, FEW_BEZIER_COUNTS))
    for k, (path, type_, basis, wrap, counts) in enumerate((
            ("/World/Linear", "linear", "bspline", "nonperiodic", FEW_LINEAR_COUNTS),
            ("/World/Cubic", "cubic", "bspline", "nonperiodic", FEW_CUBIC_COUNTS),
            ("/World/Pinned", "cubic", "bspline", "pinned", FEW_PINNED_COUNTS),
            ("/World/Bezier", "cubic", "bezier", "nonperiodic", FEW_BEZIER_COUNTS))):
        pts = np.concatenate([mf.open_curve(n, (1.5 * i, 0.0, 3.0 * k), 3.0, 0.4, i) if n > 1
                              else np.array([[1.5 * i, 0.0, 3.0 * k]]) for i, n in enumerate(counts)])
        mf.curves(st, path, counts, pts, type_, basis, wrap, widths=[0.02], widths_interp="constant")
    return _save(st, folder, "few_cvs.usda")


def write_single(folder):
    st = mf.new_stage("hairgi stiff scene: exactly one cubic bspline curve of 8 CVs (/World/Curve), "
                      "10 units long; nothing else.")
    mf.curves(st, "/World/Curve", [8], mf.open_curve(8, (0.0, 10.0, 0.0), 10.0, 1.0),
              widths=mf.taper(8), widths_interp="vertex")
    return _save(st, folder, "single.usda")


def write_empty(folder):
    st = mf.new_stage("hairgi stiff scene: an empty stage, the root Xform /World only.")
    return _save(st, folder, "empty.usda")


def write_meshes_only(folder):
    st = mf.new_stage("hairgi stiff scene: a sphere /World/Sphere (radius 5, centre at the origin) "
                      "0.5 above a 40 x 40 ground quad (y = -5.5); no curves.")
    mf.sphere_mesh(st, "/World/Sphere", (0, 0, 0), 5.0, 4)
    mf.ground_mesh(st, "/World/Ground", 40.0, -5.5)
    return _save(st, folder, "meshes_only.usda")


def write_curves_only(folder):
    st = mf.new_stage("hairgi stiff scene: 20 curves (/World/Hair), no mesh.")
    pts = _strands(np.random.default_rng(21), 20, (0, 0, 0)).reshape(-1, 3)
    mf.curves(st, "/World/Hair", [6] * 20, pts, widths=np.tile(mf.taper(6), 20))
    return _save(st, folder, "curves_only.usda")


def _write_nan(folder, with_bad):
    keep = [i for i in range(NAN_N) if with_bad or i != NAN_BAD]
    st = mf.new_stage(
        "hairgi stiff scene: /World/Hair, cubic bspline curves of 6 CVs on a 6 x 5 grid with "
        "uniform primvars:id %s. %s Ground quad below." % (
            "1000 + 7 i",
            "Curve %d has CV 1 = NaN, CV 4.x = +inf and CV 2 = %s (finite, far)." % (NAN_BAD, NAN_FAR_CV)
            if with_bad
            else "Curve %d of the scene with the bad curve is absent." % NAN_BAD))
    rng = np.random.default_rng(31)
    pts = []
    for i in range(NAN_N):
        org = (1.2 * (i % 6) + rng.uniform(-0.2, 0.2), 0.0, 1.2 * (i // 6) + rng.uniform(-0.2, 0.2))
        pts.append(mf.open_curve(6, org, 4.0 * rng.uniform(0.8, 1.0), 0.3, rng.uniform(0, 6.3)))
    pts = mf.rnd(np.stack(pts))
    if with_bad:
        pts[NAN_BAD, 1] = np.nan
        pts[NAN_BAD, 4, 0] = np.inf
        pts[NAN_BAD, 2] = NAN_FAR_CV
    c = mf.curves(st, "/World/Hair", [6] * len(keep), pts[keep].reshape(-1, 3),
                  widths=np.tile(mf.rnd(mf.taper(6), 0.0001), len(keep)), extent=False)
    UsdGeom.PrimvarsAPI(c.GetPrim()).CreatePrimvar(
        "id", Sdf.ValueTypeNames.IntArray, UsdGeom.Tokens.uniform).Set(Vt.IntArray([NAN_IDS[i] for i in keep]))
    mf.ground_mesh(st, "/World/Ground", 20.0, -4.5)
    return _save(st, folder, "nan_curve.usda" if with_bad else "nan_curve_clean.usda")


def write_nan_curve(folder):
    """One curve of many with a NaN and an infinite CV."""
    return _write_nan(folder, True)


def write_nan_curve_clean(folder):
    """The same scene without the bad curve (same ids on the others)."""
    return _write_nan(folder, False)


def write_groom(folder):
    path = os.path.join(folder, "groom.usda")
    mf.write_groom_small(path, "plain")
    return path


def write_groom_offset(folder):
    path = os.path.join(folder, "groom_offset.usda")
    mf.write_groom_small(path, "offset")
    return path


def write_groom_scaled(folder):
    path = os.path.join(folder, "groom_scaled.usda")
    mf.write_groom_small(path, "scaled")
    return path


def write_inside_mesh(folder):
    """Curves inside a closed sphere, curves touching it, curves far from it."""
    st = mf.new_stage(
        "hairgi stiff scene: a closed sphere /World/Sphere (radius %g, welded quads). "
        "/World/Inside: %d curves entirely inside it (radius <= 3.5). /World/Touching: %d "
        "radial curves rooted exactly on the surface (CV 0 at radius %g, tips at +4). "
        "/World/Far: 4 curves 20 units away." % (INSIDE_SPHERE_R, INSIDE_N, TOUCH_N, INSIDE_SPHERE_R))
    mf.sphere_mesh(st, "/World/Sphere", (0, 0, 0), INSIDE_SPHERE_R, 6)
    rng = np.random.default_rng(41)
    inside = []
    for i in range(INSIDE_N):
        o = rng.uniform(-1.5, 1.5, 3)
        inside.append(o + np.linspace(0, 1, 6)[:, None] * rng.uniform(-1.5, 1.5, 3))
    mf.curves(st, "/World/Inside", [6] * INSIDE_N, np.concatenate(inside), widths=[0.02],
              widths_interp="constant")
    touch = []
    # Roots on mesh vertices of the cube sphere (exactly on the surface).
    u, _ = mf.cube_sphere(6)
    dirs = u[rng.choice(len(u), TOUCH_N, replace=False)]
    for d in dirs:
        root = mf.rnd(INSIDE_SPHERE_R * d, 0.0001)
        touch.append(root + np.linspace(0, 4.0, 6)[:, None] * d)
    # Linear, so that the curve starts exactly at its first CV, on the surface.
    c = UsdGeom.BasisCurves.Define(st, "/World/Touching")
    c.CreateTypeAttr("linear")
    c.CreateCurveVertexCountsAttr(mf.iarr([6] * TOUCH_N))
    c.CreatePointsAttr(mf.v3f(np.concatenate(touch)))
    c.CreateWidthsAttr(mf.farr([0.02]))
    c.SetWidthsInterpolation("constant")
    far = _strands(rng, 4, (20.0, 0.0, 0.0), spread=1.0).reshape(-1, 3)
    mf.curves(st, "/World/Far", [6] * 4, far, widths=[0.02], widths_interp="constant")
    return _save(st, folder, "inside_mesh.usda")


def write_dense_clump(folder):
    """10,000 CVs inside one filter radius."""
    st = mf.new_stage(
        "hairgi stiff scene: /World/Clump, %d linear curves of %d CVs (%d CVs), random walks "
        "inside a ball of radius %g about %s: every CV is within %g of every other, less than "
        "the filter radius R = %g the test passes."
        % (CLUMP_CURVES, CLUMP_CVS, CLUMP_CURVES * CLUMP_CVS, CLUMP_BALL_R, CLUMP_CENTRE,
           2 * CLUMP_BALL_R, CLUMP_R))
    rng = np.random.default_rng(51)
    pts = np.empty((CLUMP_CURVES, CLUMP_CVS, 3))
    for c in range(CLUMP_CURVES):
        p = rng.normal(size=3)
        p *= CLUMP_BALL_R * rng.uniform() ** (1 / 3) / np.linalg.norm(p)
        for k in range(CLUMP_CVS):
            q = p + rng.normal(scale=0.03, size=3)
            if np.linalg.norm(q) > CLUMP_BALL_R:   # reflect back into the ball
                q *= (2 * CLUMP_BALL_R - np.linalg.norm(q)) / np.linalg.norm(q)
            pts[c, k] = p = q
    pts = np.asarray(CLUMP_CENTRE) + pts
    c = UsdGeom.BasisCurves.Define(st, "/World/Clump")
    c.CreateTypeAttr("linear")
    c.CreateCurveVertexCountsAttr(mf.iarr([CLUMP_CVS] * CLUMP_CURVES))
    c.CreatePointsAttr(mf.v3f(mf.rnd(pts.reshape(-1, 3), 0.0001)))
    c.CreateWidthsAttr(mf.farr([0.005]))
    c.SetWidthsInterpolation("constant")
    return _save(st, folder, "dense_clump.usda")


def _widths_scene(folder, name, value, doc):
    st = mf.new_stage(doc)
    pts = _strands(np.random.default_rng(61), 15, (0, 0, 0), spread=1.5).reshape(-1, 3)
    mf.curves(st, "/World/Hair", [6] * 15, pts, widths=[value], widths_interp="constant")
    mf.ground_mesh(st, "/World/Ground", 20.0, -5.0)
    return _save(st, folder, name)


def write_widths_zero(folder):
    return _widths_scene(folder, "widths_zero.usda", 0.0,
                         "hairgi stiff scene: 15 curves with constant widths 0 over a ground quad.")


def write_widths_huge(folder):
    return _widths_scene(folder, "widths_huge.usda", HUGE_WIDTH,
                         "hairgi stiff scene: 15 curves about 4 units long with constant widths "
                         "%g over a ground quad." % HUGE_WIDTH)


def write_wraps(folder):
    """Periodic and pinned curves of every basis."""
    st = mf.new_stage(
        "hairgi stiff scene: periodic and pinned curves of every basis under /World/Wraps "
        "(%s), two curves each; periodic curves are closed loops, pinned ones open waves."
        % ", ".join(b[0] for b in WRAP_BASES))
    for i, (name, type_, basis, wrap, counts) in enumerate(WRAP_BASES):
        org = np.array([8.0 * (i % 4), 0.0, 8.0 * (i // 4)])
        pts = []
        for j, n in enumerate(counts):
            if wrap == "periodic":
                pts.append(mf.loop_curve(n, org + (3.0 * j, 0.0, 0.0), 1.2, phase=0.3 * j))
            else:
                pts.append(mf.open_curve(n, org + (3.0 * j, 2.0, 0.0), 4.0, 0.8, phase=0.5 * j))
        mf.curves(st, "/World/Wraps/" + name, counts, np.concatenate(pts), type_, basis, wrap,
                  widths=[0.02], widths_interp="constant")
    return _save(st, folder, "wraps.usda")


def width_values(kind):
    """The authored widths of /World/Widths/<kind> (see write_widths_interp)."""
    rng = np.random.default_rng(71 + WIDTH_PRIMS.index(kind))
    n_curves, n_cvs = len(WIDTH_COUNTS), sum(WIDTH_COUNTS)
    sizes = {"Constant": 1, "Single": 1, "Uniform": n_curves, "Vertex": n_cvs,
             "Varying": sum(n - 3 + 1 for n in WIDTH_COUNTS),  # segments + 1 per curve
             "FaceVarying": n_cvs}
    return mf.rnd(rng.uniform(0.005, 0.05, sizes[kind]), 0.0001)


def write_widths_interp(folder):
    """Every widths interpolation on the same three cubic bspline curves."""
    st = mf.new_stage(
        "hairgi stiff scene: /World/Widths/<Kind>, each 3 cubic bspline nonperiodic curves of 7 "
        "CVs (4 segments), widths %s: Constant (1 value), Uniform (3), Varying (15: segments + 1 "
        "per curve), Vertex (21), FaceVarying (21; not defined for curves), Single (1 value, no "
        "interpolation authored)." % ", ".join(WIDTH_PRIMS))
    rng = np.random.default_rng(70)
    for i, kind in enumerate(WIDTH_PRIMS):
        pts = np.concatenate([mf.open_curve(n, (6.0 * i + 1.5 * j, 0.0, 0.0), 4.0, 0.5, rng.uniform(0, 6))
                              for j, n in enumerate(WIDTH_COUNTS)])
        interp = {"Constant": "constant", "Uniform": "uniform", "Varying": "varying", "Vertex": "vertex",
                  "FaceVarying": "faceVarying", "Single": None}[kind]
        mf.curves(st, "/World/Widths/" + kind, WIDTH_COUNTS, pts, widths=width_values(kind),
                  widths_interp=interp)
    return _save(st, folder, "widths_interp.usda")


SCENES = {
    "degenerate": write_degenerate,
    "few_cvs": write_few_cvs,
    "single": write_single,
    "empty": write_empty,
    "meshes_only": write_meshes_only,
    "curves_only": write_curves_only,
    "nan_curve": write_nan_curve,
    "nan_curve_clean": write_nan_curve_clean,
    "groom": write_groom,
    "groom_offset": write_groom_offset,
    "groom_scaled": write_groom_scaled,
    "inside_mesh": write_inside_mesh,
    "dense_clump": write_dense_clump,
    "widths_zero": write_widths_zero,
    "widths_huge": write_widths_huge,
    "wraps": write_wraps,
    "widths_interp": write_widths_interp,
}


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1 or argv[0].startswith("-"):
        sys.exit("usage: stiff_scenes.py OUTDIR")
    os.makedirs(argv[0], exist_ok=True)
    for name, write in SCENES.items():
        path = write(argv[0])
        stage = Usd.Stage.Open(path)
        if stage is None:
            sys.exit("failed to reopen %s" % path)
        print("%-18s %s" % (name, stage.GetRootLayer().documentation[:100]))


if __name__ == "__main__":
    main()
