#!/usr/bin/env python
"""Write hairgi's bundled example scene: a head and shoulders with long, clumped hair.

    python examples/make_groom.py OUT.usda [--curves N] [--cvs-per-curve M]
                                           [--frames F] [--seed S]

Units are centimetres (metersPerUnit 0.01), Y up. The character faces +Z; the
camera looks at it from behind, three-quarters. The same arguments always give
a byte-identical file. Needs only usd-core and numpy.

Scene layout:

    /World                      Xform (defaultPrim)
      /Looks/Skin, /Looks/Shirt, /Looks/Hair   UsdPreviewSurface materials
      /Character                Xform, time-sampled head turn/tilt about the neck
        /Head                   Mesh, squashed sphere (quads), skin material
        /Torso                  Mesh, rounded box (superellipsoid), shirt material
        /Hair                   BasisCurves, cubic bspline nonperiodic, N curves
      /Camera                   perspective camera, static
      /Lights/Key               DistantLight, warm
      /Lights/Dome              DomeLight, constant colour, no texture
    /Render/Settings            RenderSettings, 1920x1080, camera -> /World/Camera

The hair is built in /World/Character's space and kept out of the head and
torso, which are analytic superellipsoids |x/a|^p + |y/b|^p + |z/c|^p = 1, so the
push-out is exact.
"""

import argparse
import os
import sys
import time

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdRender, UsdShade, Vt

# --------------------------------------------------------------------------
# Shapes (Character space, centimetres)

HEAD_CENTER = np.array([0.0, 152.0, 0.0])
HEAD_RADII = np.array([7.8, 9.0, 9.6])       # 18 cm tall, a little narrow
HEAD_POWER = 2.0                              # ellipsoid
TORSO_CENTER = np.array([0.0, 121.0, -0.5])
TORSO_RADII = np.array([22.5, 19.0, 11.0])   # 45 cm wide, top at y = 140
TORSO_POWER = 3.0                             # box-ish, rounded
NECK_PIVOT = np.array([0.0, 141.0, -1.0])

HEAD_MARGIN = 0.15     # cm kept between CVs and the head (covers B-spline chord sag)
TORSO_MARGIN = 0.25    # cm kept between CVs and the torso
ROOT_LIFT = 0.05       # roots sit this far above the scalp


class Superellipsoid:
    """|x/a|^p + |y/b|^p + |z/c|^p = 1 around a centre; f is homogeneous of degree p,
    so scaling a point radially by f^(-1/p) lands it exactly on the surface."""

    def __init__(self, center, radii, power):
        self.c = np.asarray(center, float)
        self.r = np.asarray(radii, float)
        self.p = float(power)

    def level(self, pts):
        d = (np.asarray(pts, float) - self.c) / self.r
        return np.sum(np.abs(d) ** self.p, axis=-1) ** (1.0 / self.p)  # 1 on the surface

    def surface(self, dirs):
        """Surface points along the given directions from the centre."""
        dirs = np.asarray(dirs, float)
        lv = np.sum(np.abs(dirs / self.r) ** self.p, axis=-1) ** (1.0 / self.p)
        return self.c + dirs / lv[..., None]

    def normal(self, pts):
        d = (np.asarray(pts, float) - self.c) / self.r
        g = np.sign(d) * np.abs(d) ** (self.p - 1.0) / self.r
        return g / np.linalg.norm(g, axis=-1, keepdims=True)

    def push_out(self, pts, margin):
        """Move points closer than `margin` (radially) to the surface, or inside,
        out to `margin` beyond it, along the ray from the centre."""
        pts = np.array(pts, float)
        d = pts - self.c
        dist = np.linalg.norm(d, axis=-1)
        d = np.where(dist[..., None] < 1e-9, np.array([0.0, 1.0, 0.0]), d)
        dist = np.maximum(dist, 1e-9)
        s = d / self.level(self.c + d)[..., None]      # surface point (relative)
        slen = np.linalg.norm(s, axis=-1)
        need = dist < slen + margin
        out = s * (1.0 + margin / slen)[..., None]
        return np.where(need[..., None], self.c + out, pts)


HEAD = Superellipsoid(HEAD_CENTER, HEAD_RADII, HEAD_POWER)
TORSO = Superellipsoid(TORSO_CENTER, TORSO_RADII, TORSO_POWER)


def collide(pts, extra=0.0):
    for _ in range(2):
        pts = HEAD.push_out(pts, HEAD_MARGIN + extra)
        pts = TORSO.push_out(pts, TORSO_MARGIN + extra)
    return pts


# --------------------------------------------------------------------------
# Meshes


def cube_sphere(n):
    """Welded quad cube-sphere: unit directions (V, 3) and outward-wound quads (F, 4)."""
    keys = {}
    lattice = []
    faces = []

    def vid(ijk):
        k = tuple(int(v) for v in ijk)
        if k not in keys:
            keys[k] = len(lattice)
            lattice.append(k)
        return keys[k]

    # each cube face: fixed axis a at side s, spanned by axes (b, c) so (b x c) = s*a
    for a in range(3):
        b, c = (a + 1) % 3, (a + 2) % 3
        for s in (-1, 1):
            for i in range(n):
                for j in range(n):
                    quad = []
                    for di, dj in ((0, 0), (1, 0), (1, 1), (0, 1)):
                        ijk = [0, 0, 0]
                        ijk[a] = s * n
                        ijk[b] = 2 * (i + di) - n
                        ijk[c] = 2 * (j + dj) - n
                        quad.append(vid(ijk))
                    if s < 0:
                        quad = quad[::-1]
                    faces.append(quad)
    q = np.array(lattice, float) / n                      # on the cube [-1, 1]^3
    x, y, z = q[:, 0], q[:, 1], q[:, 2]
    # even-ish spherical mapping of the cube
    u = np.stack([
        x * np.sqrt(1 - y * y / 2 - z * z / 2 + y * y * z * z / 3),
        y * np.sqrt(1 - z * z / 2 - x * x / 2 + z * z * x * x / 3),
        z * np.sqrt(1 - x * x / 2 - y * y / 2 + x * x * y * y / 3),
    ], axis=1)
    return u, np.array(faces, np.int32)


def shape_mesh(shape, n):
    dirs, faces = cube_sphere(n)
    pts = shape.surface(dirs)
    nrm = shape.normal(pts)
    # sanity: every quad wound counter-clockwise seen from outside (right-handed)
    p = pts[faces]
    fn = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    assert np.all(np.sum(fn * (p.mean(axis=1) - shape.c), axis=1) > 0)
    return pts, faces, nrm


# --------------------------------------------------------------------------
# Hair


def on_scalp(u):
    """Scalp mask on unit directions from the head centre: the upper back of the head,
    clear of the face and ears."""
    x, y, z = u[:, 0], u[:, 1], u[:, 2]
    return (y > -0.3) & (z < 0.45) & ~((z > -0.05) & (y < 0.3)) & ~((z > 0.15) & (y < 0.55))


def sample_scalp(rng, count):
    out = []
    have = 0
    while have < count:
        v = rng.normal(size=(max(4 * count, 1024), 3))
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        v = v[on_scalp(v)]
        out.append(v)
        have += len(v)
    return np.concatenate(out)[:count]


def farthest_points(cands, k):
    chosen = [0]
    d = np.linalg.norm(cands - cands[0], axis=1)
    for _ in range(1, k):
        i = int(np.argmax(d))
        chosen.append(i)
        d = np.minimum(d, np.linalg.norm(cands - cands[i], axis=1))
    return cands[chosen]


def grow_guides(roots, lengths, steps):
    """Follow-the-leader growth under gravity with a backward bias, kept out of
    the head and torso. roots (K, 3) on the scalp; returns (K, steps, 3)."""
    k = len(roots)
    grav = np.array([0.0, -1.0, 0.0])
    back = np.array([0.0, 0.0, -0.45])   # hair is combed back, near the scalp only
    n = HEAD.normal(roots)
    comb = (grav + back) / np.linalg.norm(grav + back)
    tang = comb - np.sum(comb * n, axis=1, keepdims=True) * n
    tl = np.linalg.norm(tang, axis=1, keepdims=True)
    tang = np.where(tl > 1e-6, tang / np.maximum(tl, 1e-9), np.array([0.0, 0.0, -1.0]))
    d = tang + 0.3 * n
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    # strands from the sides of the head drift outwards, so they land on the shoulders
    drift = np.stack([0.8 * n[:, 0], np.zeros(k), 0.3 * np.minimum(n[:, 2], 0.0)], axis=1)
    seg = (lengths / (steps - 1))[:, None]
    out = np.empty((k, steps, 3))
    out[:, 0] = roots
    p = roots.copy()
    for s in range(1, steps):
        q = collide(p + seg * d)
        for _ in range(2):  # keep the segment length after the push-out
            step = q - p
            step /= np.linalg.norm(step, axis=1, keepdims=True)
            q = collide(p + seg * step)
        step = q - p
        step /= np.linalg.norm(step, axis=1, keepdims=True)
        fall = grav + (back + drift) * np.exp(-8.0 * s / steps)
        fall /= np.linalg.norm(fall, axis=1, keepdims=True)
        d = 0.82 * step + 0.18 * fall
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        out[:, s] = q
        p = q
    return out


def sample_polyline(poly, u):
    """poly (C, S, 3), u (C, M) in [0, S-1]: linear interpolation along each polyline."""
    s = poly.shape[1]
    i0 = np.clip(np.floor(u).astype(int), 0, s - 2)
    f = (u - i0)[..., None]
    rows = np.arange(poly.shape[0])[:, None]
    return poly[rows, i0] * (1 - f) + poly[rows, i0 + 1] * f


def build_hair(rng, n_curves, n_cvs, n_frames):
    n_clumps = int(np.clip(round(n_curves / 35), 1, 120))
    n_clumps = min(n_clumps, n_curves)
    guide_dirs = farthest_points(sample_scalp(rng, 20000), n_clumps)
    guide_roots = HEAD.surface(guide_dirs)
    guide_roots = guide_roots + ROOT_LIFT * HEAD.normal(guide_roots)
    guide_len = rng.uniform(38.0, 46.0, n_clumps)
    sim_steps = 97
    guides = grow_guides(guide_roots, guide_len, sim_steps)

    # members: own roots on the scalp, clumped to the nearest guide root
    dirs = sample_scalp(rng, n_curves)
    roots = HEAD.surface(dirs)
    roots = roots + ROOT_LIFT * HEAD.normal(roots)
    clump = np.argmin(np.linalg.norm(roots[:, None, :] - guide_roots[None, :, :], axis=2), axis=1)
    # stable ordering: by clump, then as sampled
    order = np.argsort(clump, kind="stable")
    roots, clump, dirs = roots[order], clump[order], dirs[order]
    offset = roots - guide_roots[clump]

    t = np.linspace(0.0, 1.0, n_cvs)[None, :]                  # (1, M)
    length_frac = rng.uniform(0.93, 1.0, (n_curves, 1))
    base = sample_polyline(guides[clump], t * length_frac * (sim_steps - 1))
    tip_tight = rng.uniform(0.15, 0.35, (n_curves, 1))
    w = 1.0 - (1.0 - tip_tight) * t ** 0.7                       # clump narrows to the tip
    # a little smooth frizz, growing to the tip
    fr_amp = rng.uniform(0.1, 0.45, (n_curves, 1, 1))
    fr_vec = rng.normal(size=(n_curves, 2, 3))
    fr_ph = rng.uniform(0, 2 * np.pi, (n_curves, 2))
    fr_freq = rng.uniform(1.0, 3.0, (n_curves, 2))
    frizz = (fr_vec[:, None, 0] * np.sin(fr_freq[:, :1] * np.pi * t + fr_ph[:, :1])[..., None]
             + fr_vec[:, None, 1] * np.cos(fr_freq[:, 1:] * np.pi * t + fr_ph[:, 1:])[..., None])
    frizz = frizz * fr_amp * (t ** 1.5)[..., None]
    rest = base + offset[:, None, :] * w[..., None] + frizz
    rest[:, 0] = roots

    # per-frame sway of the tips, one phase and direction per clump
    sw_ph = rng.uniform(0, 2 * np.pi, n_clumps)
    sw_dir = rng.normal(size=(n_clumps, 3)) * np.array([1.0, 0.15, 0.6])
    sw_dir /= np.linalg.norm(sw_dir, axis=1, keepdims=True)
    sw_amp = rng.uniform(0.8, 1.8, n_clumps)
    # B-spline curves cut inside their CVs where they bend round a shape: keep the CVs
    # further out when they are sparse (chord sag ~ seg^2 / 8r, r >= 5 cm here)
    seg = 45.0 / (n_cvs - 1)
    extra = 1.5 * seg * seg / (8.0 * 5.0)
    frames = []
    for fi in range(n_frames):
        s = sw_amp * (np.sin(0.9 * fi + sw_ph) - np.sin(sw_ph))          # frame 1 is the rest pose
        disp = (s[:, None] * sw_dir)[clump][:, None, :] * (t ** 2)[..., None]
        pts = collide((rest + disp).reshape(-1, 3), extra)
        pts = pts.reshape(n_curves, n_cvs, 3)
        pts[:, 0] = roots
        frames.append(pts)

    widths = 0.004 + (0.02 - 0.004) * (1.0 - t[0]) ** 1.2           # root 0.02 -> tip 0.004
    base_col = np.array([0.80, 0.60, 0.34])
    clump_tint = rng.normal(0, 0.035, (n_clumps, 1))
    col = base_col * (1.0 + clump_tint[clump] + rng.normal(0, 0.025, (n_curves, 1)))
    col = col + rng.normal(0, 0.01, (n_curves, 3))
    col = np.clip(col, 0.0, 1.0)
    return frames, np.tile(widths, n_curves), col, n_clumps


# --------------------------------------------------------------------------
# USD helpers


def q(a, step):
    """Quantize to a grid (keeps the .usda compact: float32 prints shortest form)."""
    return np.round(np.asarray(a, float) / step) * step + 0.0  # + 0.0: no "-0" in the text


def vec3f(a):
    return Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(a, dtype=np.float32))


def extent_of(pts, widths=None):
    pts = np.asarray(pts, float)
    half = 0.0 if widths is None else np.max(widths) * 0.5
    lo = pts.min(axis=0) - half
    hi = pts.max(axis=0) + half
    return vec3f(q(np.stack([np.floor(lo * 1000) / 1000, np.ceil(hi * 1000) / 1000]), 0.001))


def preview_material(stage, path, color, roughness):
    mat = UsdShade.Material.Define(stage, path)
    sh = UsdShade.Shader.Define(stage, path.AppendChild("PreviewSurface"))
    sh.CreateIdAttr("UsdPreviewSurface")
    sh.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*color))
    sh.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(float(roughness))
    mat.CreateSurfaceOutput().ConnectToSource(sh.ConnectableAPI(), "surface")
    return mat


def define_mesh(stage, path, shape, n, color, material):
    pts, faces, nrm = shape_mesh(shape, n)
    m = UsdGeom.Mesh.Define(stage, path)
    m.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)   # authored normals are meaningful
    m.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
    m.CreatePointsAttr(vec3f(q(pts, 0.0001)))
    m.CreateFaceVertexCountsAttr(Vt.IntArray([4] * len(faces)))
    m.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(faces.reshape(-1).astype(np.int32)))
    m.CreateNormalsAttr(vec3f(q(nrm, 0.0001)))
    m.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    m.CreateExtentAttr(extent_of(pts))
    m.CreateDisplayColorAttr(Vt.Vec3fArray([Gf.Vec3f(*color)]))  # constant
    m.CreateDoubleSidedAttr(False)
    UsdShade.MaterialBindingAPI.Apply(m.GetPrim()).Bind(material)
    return m, len(faces)


def look_at(eye, target, up=(0.0, 1.0, 0.0)):
    """Camera-to-world matrix (row vectors, USD) looking from eye at target, -Z forward."""
    eye, target, up = (np.asarray(v, float) for v in (eye, target, up))
    z = eye - target
    z /= np.linalg.norm(z)
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return Gf.Matrix4d(x[0], x[1], x[2], 0, y[0], y[1], y[2], 0, z[0], z[1], z[2], 0,
                       eye[0], eye[1], eye[2], 1)


# --------------------------------------------------------------------------


def build_stage(n_curves, n_cvs, n_frames, seed):
    rng = np.random.default_rng(seed)
    stage = Usd.Stage.CreateInMemory("groom.usda")
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 0.01)
    stage.SetStartTimeCode(1)
    stage.SetEndTimeCode(n_frames)
    stage.SetFramesPerSecond(24)
    stage.SetTimeCodesPerSecond(24)
    stage.SetMetadata("renderSettingsPrimPath", "/Render/Settings")
    stage.GetRootLayer().documentation = (
        "hairgi example groom: head and shoulders with %d clumped long-hair curves "
        "(cubic bspline, %d CVs each), %d frames, seed %d. Written by examples/make_groom.py; "
        "centimetres, Y up." % (n_curves, n_cvs, n_frames, seed))

    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    looks = UsdGeom.Scope.Define(stage, "/World/Looks")
    skin = preview_material(stage, looks.GetPath().AppendChild("Skin"), (0.82, 0.60, 0.48), 0.55)
    shirt = preview_material(stage, looks.GetPath().AppendChild("Shirt"), (0.16, 0.32, 0.44), 0.8)
    hair_mat = preview_material(stage, looks.GetPath().AppendChild("Hair"), (0.80, 0.60, 0.34), 0.35)

    # Character: head turn (Y) and tilt (X, Z) about the neck
    char = UsdGeom.Xform.Define(stage, "/World/Character")
    piv = char.AddTranslateOp(opSuffix="pivot")
    piv.Set(Gf.Vec3d(*NECK_PIVOT))
    rot = char.AddRotateXYZOp()
    char.AddTranslateOp(opSuffix="pivot", isInverseOp=True)
    for fi in range(n_frames):
        ph = fi / max(n_frames - 1, 1)
        turn = 9.0 * np.sin(np.pi * ph) - 3.0 * ph         # degrees
        tilt = 4.0 * np.sin(0.5 * np.pi * ph)
        roll = -2.5 * np.sin(np.pi * ph)
        rot.Set(Gf.Vec3f(*(float(round(v, 4)) + 0.0 for v in (tilt, turn, roll))),
                Usd.TimeCode(fi + 1))

    _, head_faces = define_mesh(stage, "/World/Character/Head", HEAD, 16, (0.82, 0.60, 0.48), skin)
    _, torso_faces = define_mesh(stage, "/World/Character/Torso", TORSO, 14, (0.16, 0.32, 0.44), shirt)

    frames, widths, colors, n_clumps = build_hair(rng, n_curves, n_cvs, n_frames)
    hair = UsdGeom.BasisCurves.Define(stage, "/World/Character/Hair")
    hair.CreateTypeAttr(UsdGeom.Tokens.cubic)
    hair.CreateBasisAttr(UsdGeom.Tokens.bspline)
    hair.CreateWrapAttr(UsdGeom.Tokens.nonperiodic)
    hair.CreateCurveVertexCountsAttr(Vt.IntArray([n_cvs] * n_curves))
    widths = q(widths, 0.0001)
    hair.CreateWidthsAttr(Vt.FloatArray.FromNumpy(widths.astype(np.float32)))
    hair.SetWidthsInterpolation(UsdGeom.Tokens.vertex)
    pattr = hair.CreatePointsAttr()
    eattr = hair.CreateExtentAttr()
    for fi, pts in enumerate(frames):
        flat = q(pts.reshape(-1, 3), 0.01)
        pattr.Set(vec3f(flat), Usd.TimeCode(fi + 1))
        eattr.Set(extent_of(flat, widths), Usd.TimeCode(fi + 1))
    pv = UsdGeom.PrimvarsAPI(hair.GetPrim())
    dc = pv.CreatePrimvar("displayColor", Sdf.ValueTypeNames.Color3fArray, UsdGeom.Tokens.uniform)
    dc.Set(vec3f(q(colors, 0.001)))
    ids = pv.CreatePrimvar("id", Sdf.ValueTypeNames.IntArray, UsdGeom.Tokens.uniform)
    ids.Set(Vt.IntArray.FromNumpy(np.arange(n_curves, dtype=np.int32)))
    UsdShade.MaterialBindingAPI.Apply(hair.GetPrim()).Bind(hair_mat)

    # Camera: behind, three-quarters, framing head and shoulders (static, world space)
    cam = UsdGeom.Camera.Define(stage, "/World/Camera")
    cam.CreateProjectionAttr(UsdGeom.Tokens.perspective)
    cam.CreateFocalLengthAttr(50.0)
    cam.CreateHorizontalApertureAttr(36.0)
    cam.CreateVerticalApertureAttr(20.25)          # 16:9, matches 1920x1080
    cam.CreateClippingRangeAttr(Gf.Vec2f(1.0, 10000.0))
    cam.CreateFocusDistanceAttr(200.0)
    cam.CreateFStopAttr(0.0)
    eye = (110.0, 163.0, -165.0)
    target = (0.0, 134.0, -4.0)
    cam.AddTransformOp().Set(look_at(eye, target))

    lights = UsdGeom.Scope.Define(stage, "/World/Lights")
    key = UsdLux.DistantLight.Define(stage, lights.GetPath().AppendChild("Key"))
    key.CreateIntensityAttr(3.0)
    key.CreateColorAttr(Gf.Vec3f(1.0, 0.88, 0.72))
    key.CreateAngleAttr(1.0)
    # light travels along its -Z: from above, behind and camera-left of the character
    key.AddRotateXYZOp().Set(Gf.Vec3f(-50.0, 200.0, 0.0))
    dome = UsdLux.DomeLight.Define(stage, lights.GetPath().AppendChild("Dome"))
    dome.CreateIntensityAttr(0.5)
    dome.CreateColorAttr(Gf.Vec3f(0.72, 0.80, 1.0))

    UsdGeom.Scope.Define(stage, "/Render")
    rs = UsdRender.Settings.Define(stage, "/Render/Settings")
    rs.CreateResolutionAttr(Gf.Vec2i(1920, 1080))
    rs.CreatePixelAspectRatioAttr(1.0)
    rs.CreateCameraRel().SetTargets([cam.GetPath()])

    info = dict(curves=n_curves, cvs=n_cvs, frames=n_frames, clumps=n_clumps,
                head_faces=head_faces, torso_faces=torso_faces)
    return stage, info


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", help="output layer (.usda; .usdc or .usd also work)")
    ap.add_argument("--curves", type=int, default=3000)
    ap.add_argument("--cvs-per-curve", type=int, default=24)
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--seed", type=int, default=7)
    a = ap.parse_args(argv)
    if a.curves < 1:
        ap.error("--curves must be at least 1")
    if a.cvs_per_curve < 4:
        ap.error("--cvs-per-curve must be at least 4 (cubic bspline)")
    if a.frames < 1:
        ap.error("--frames must be at least 1")
    t0 = time.perf_counter()
    stage, info = build_stage(a.curves, a.cvs_per_curve, a.frames, a.seed)
    d = os.path.dirname(os.path.abspath(a.out))
    os.makedirs(d, exist_ok=True)
    if not stage.GetRootLayer().Export(a.out):
        sys.exit("failed to write %s" % a.out)
    print("wrote %s: %d curves x %d CVs (%d clumps), %d frames, head %d + torso %d quads, "
          "%.1f MB in %.1fs" % (a.out, info["curves"], info["cvs"], info["clumps"], info["frames"],
                                info["head_faces"], info["torso_faces"],
                                os.path.getsize(a.out) / 1e6, time.perf_counter() - t0))


if __name__ == "__main__":
    main()
