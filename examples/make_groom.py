#!/usr/bin/env python
"""Write hairgi's example grooms: a head and shoulders with long, clumped hair (the
bundled example), long straight hair on the same character, or short curly fur on a ball.

    python examples/make_groom.py OUT.usda [--style head|long|fur] [--curves N]
                                           [--cvs M] [--frames F] [--seed S]

Four grooms of different character, for accuracy tests of the hair AO:

    head  (the default; the bundled example) 35-46 cm blonde hair in tight clumps of
          about 35 curves, rooted on the upper back of the scalp, combed back and
          falling down the back onto the shoulders, with a little frizz.
    long  42-60 cm straight dark hair from the whole scalp with a centre parting, in
          loose clumps of about 15 and with hardly any frizz, falling well below the
          shoulders: down the back and, from the sides, over the shoulders. The same
          head, torso and hair widths as head.
    locks 400 thick locks (0.9 cm wide at the root, 0.6 at the tip: about as wide as
          their spacing on the scalp), 28-40 cm, from the whole scalp in loose groups of
          about 6: hair that is thick against its spacing (dreadlocks, stylised hair, a
          DCC's default strand radius). The same head and torso.
    fur   short curly fur on a ball (radius 10 cm, resting on y = 0; no head or torso):
          curves rooted evenly over the whole sphere, 1.5-3 cm long, thinner than hair,
          each a small helix (0.15-0.3 cm radius, 1-1.5 turns, at most 100 degrees per
          CV span) round its growth direction, leaning along a smooth flow; neighbours
          curl alike, so the fur forms locks. Meant for --curves 20000.

--curves (default 3000), --frames (4) and --seed (7) apply to every style;
--cvs (at least 4; --cvs-per-curve is the same option) defaults to 24 for head and long
and to 6 for fur. Large grooms are quick: 30,000 curves x 400 CVs (12M CVs) take
about 13 CPU s (11 user, 2 system) and 1 GB, built and written a block of CVs at a time.

Units are centimetres (metersPerUnit 0.01), Y up. The character faces +Z; the
camera looks at it from behind, three-quarters (at the ball from the front, right
and above). The same arguments always give a byte-identical file. Needs only
usd-core and numpy.

Scene layout:

    /World                      Xform (defaultPrim)
      /Looks/Skin, /Looks/Shirt, /Looks/Hair   UsdPreviewSurface materials (fur: no Shirt)
      /Character                Xform, time-sampled head turn/tilt about the neck
                                (fur: a slight roll and spin of the ball about its centre)
        /Head                   Mesh, squashed sphere (quads), skin material
        /Torso                  Mesh, rounded box (superellipsoid), shirt material
        /Ball                   fur only, instead of Head and Torso: Mesh, sphere (quads)
        /Hair                   BasisCurves, cubic bspline nonperiodic, N curves
      /Camera                   perspective camera, static
      /Lights/Key               DistantLight, warm
      /Lights/Dome              DomeLight, constant colour, no texture
    /Render/Settings            RenderSettings, 1920x1080, camera -> /World/Camera

The hair is built in /World/Character's space and kept out of the head and
torso (or the ball), which are analytic superellipsoids |x/a|^p + |y/b|^p + |z/c|^p = 1,
so the push-out is exact.
"""

import argparse
import os
import sys
import time
from types import SimpleNamespace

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
BALL_CENTER = np.array([0.0, 10.0, 0.0])     # fur: the ball rests on y = 0
BALL_RADIUS = 10.0
BALL_SKIN = (0.42, 0.33, 0.28)
FUR_COLOR = (0.55, 0.44, 0.33)               # grey-brown

HEAD_MARGIN = 0.15     # cm kept between CVs and the head (covers B-spline chord sag)
TORSO_MARGIN = 0.25    # cm kept between CVs and the torso
BALL_MARGIN = 0.05     # cm kept between CVs and the ball (fur stands off it, little sag)
ROOT_LIFT = 0.05       # roots sit this far above the scalp (or the ball)

GRAVITY = np.array([0.0, -1.0, 0.0])

# Large grooms are built and written this many CVs at a time (see build_hair).
CVS_PER_BLOCK = 1 << 18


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
BALL = Superellipsoid(BALL_CENTER, [BALL_RADIUS] * 3, 2.0)    # level = distance / radius

HEAD_AND_TORSO = ((HEAD, HEAD_MARGIN), (TORSO, TORSO_MARGIN))
BALL_ONLY = ((BALL, BALL_MARGIN),)


def collide(pts, extra=0.0, bodies=HEAD_AND_TORSO):
    """Push points out of each (shape, margin) of bodies, twice round (the shapes touch)."""
    for _ in range(2):
        for shape, margin in bodies:
            pts = shape.push_out(pts, margin + extra)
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
# Hair on the head (styles head and long)


def on_scalp(u):
    """Scalp mask on unit directions from the head centre: the upper back of the head,
    clear of the face and ears."""
    x, y, z = u[:, 0], u[:, 1], u[:, 2]
    return (y > -0.3) & (z < 0.45) & ~((z > -0.05) & (y < 0.3)) & ~((z > 0.15) & (y < 0.55))


def on_full_scalp(u):
    """Scalp mask for the long groom: the whole scalp down to the nape and round the
    ears, clear of the face and of the ears and the skin in front of them."""
    x, y, z = u[:, 0], u[:, 1], u[:, 2]
    return ((y > -0.35) & (z < 0.55) & ~((z > 0.2) & (y < 0.55))
            & ~((np.abs(x) > 0.8) & (y < 0.2) & (z > -0.35)))


def sample_scalp(rng, count, mask=on_scalp):
    out = []
    have = 0
    while have < count:
        v = rng.normal(size=(max(4 * count, 1024), 3))
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        v = v[mask(v)]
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


def comb_back(n):
    """Head groom's combing, from the scalp normals n (K, 3) at the roots: the start
    direction (combed back, lifted 0.3 off the scalp) and a bias that pulls the strands
    near the scalp only (back, and outwards from the sides so they land on the shoulders)."""
    back = np.array([0.0, 0.0, -0.45])
    comb = (GRAVITY + back) / np.linalg.norm(GRAVITY + back)
    drift = np.stack([0.8 * n[:, 0], np.zeros(len(n)), 0.3 * np.minimum(n[:, 2], 0.0)], axis=1)
    return comb, 0.3, back + drift


def comb_parted(n):
    """Long groom's combing (see comb_back): from a centre parting down both sides,
    lifted a little more; near the scalp the strands drift outwards, and forwards or
    backwards with the side of the head they grow on (over the shoulders, down the back)."""
    away = np.sign(n[:, 0]) * np.clip(n[:, 1], 0.0, None)    # away from the parting, on top
    comb = GRAVITY + np.stack([1.3 * away, np.zeros(len(n)), np.full(len(n), -0.2)], axis=1)
    comb /= np.linalg.norm(comb, axis=1, keepdims=True)
    drift = np.stack([0.9 * n[:, 0], np.zeros(len(n)),
                      0.7 * n[:, 2] * np.where(n[:, 2] > 0, np.abs(n[:, 0]), 1.0)], axis=1)
    return comb, 0.45, drift


def grow_guides(roots, lengths, steps, comb=comb_back):
    """Follow-the-leader growth under gravity, combed by comb (comb_back, comb_parted),
    kept out of the head and torso. roots (K, 3) on the scalp; returns (K, steps, 3)."""
    n = HEAD.normal(roots)
    comb, lift, bias = comb(n)
    tang = comb - np.sum(comb * n, axis=1, keepdims=True) * n
    tl = np.linalg.norm(tang, axis=1, keepdims=True)
    tang = np.where(tl > 1e-6, tang / np.maximum(tl, 1e-9), np.array([0.0, 0.0, -1.0]))
    d = tang + lift * n
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    seg = (lengths / (steps - 1))[:, None]
    out = np.empty((len(roots), steps, 3))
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
        fall = GRAVITY + bias * np.exp(-8.0 * s / steps)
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


# What tells the head-and-shoulders grooms apart (ranges are uniform per clump or curve)
HEAD_LOOK = SimpleNamespace(
    scalp=on_scalp, comb=comb_back,
    curves_per_clump=35, max_clumps=120,    # tight clumps
    length=(38.0, 46.0), sim_steps=97,      # guide length (cm; members 93-100 % of it)
    tip_tight=(0.15, 0.35),                 # clump width at the tip, relative to the root
    frizz=(0.1, 0.45),                      # cm at the tip
    sway=(0.8, 1.8),                        # cm at the tip, per clump
    color=(0.80, 0.60, 0.34),               # blonde
    typical_length=45.0)                    # cm, sizes the chord-sag margin
LONG_LOOK = SimpleNamespace(
    scalp=on_full_scalp, comb=comb_parted,
    curves_per_clump=15, max_clumps=250,    # loose: many small clumps that hardly narrow
    length=(45.0, 60.0), sim_steps=121,
    tip_tight=(0.65, 0.9),
    frizz=(0.02, 0.1),                      # nearly straight
    sway=(0.6, 1.4),
    color=(0.30, 0.19, 0.11),               # dark brown
    typical_length=55.0)
LOCKS_LOOK = SimpleNamespace(
    scalp=on_full_scalp, comb=comb_parted,
    curves_per_clump=6, max_clumps=80,      # locks hang in loose groups
    length=(28.0, 40.0), sim_steps=97,
    tip_tight=(0.7, 0.95),
    frizz=(0.1, 0.4),
    sway=(0.8, 1.8),
    color=(0.22, 0.14, 0.09),               # dark brown
    typical_length=35.0,
    width=(0.9, 0.6))                       # cm, root -> tip: about the locks' spacing


def build_hair(rng, n_curves, n_cvs, n_frames, look=HEAD_LOOK):
    n_clumps = int(np.clip(round(n_curves / look.curves_per_clump), 1, look.max_clumps))
    n_clumps = min(n_clumps, n_curves)
    guide_dirs = farthest_points(sample_scalp(rng, 20000, look.scalp), n_clumps)
    guide_roots = HEAD.surface(guide_dirs)
    guide_roots = guide_roots + ROOT_LIFT * HEAD.normal(guide_roots)
    guide_len = rng.uniform(*look.length, n_clumps)
    sim_steps = look.sim_steps
    guides = grow_guides(guide_roots, guide_len, sim_steps, look.comb)

    # members: own roots on the scalp, clumped to the nearest guide root
    dirs = sample_scalp(rng, n_curves, look.scalp)
    roots = HEAD.surface(dirs)
    roots = roots + ROOT_LIFT * HEAD.normal(roots)
    clump = np.argmin(np.linalg.norm(roots[:, None, :] - guide_roots[None, :, :], axis=2), axis=1)
    # stable ordering: by clump, then as sampled
    order = np.argsort(clump, kind="stable")
    roots, clump, dirs = roots[order], clump[order], dirs[order]
    offset = roots - guide_roots[clump]

    t = np.linspace(0.0, 1.0, n_cvs)[None, :]                  # (1, M)
    length_frac = rng.uniform(0.93, 1.0, (n_curves, 1))
    tip_tight = rng.uniform(*look.tip_tight, (n_curves, 1))
    # a little smooth frizz, growing to the tip
    fr_amp = rng.uniform(*look.frizz, (n_curves, 1, 1))
    fr_vec = rng.normal(size=(n_curves, 2, 3))
    fr_ph = rng.uniform(0, 2 * np.pi, (n_curves, 2))
    fr_freq = rng.uniform(1.0, 3.0, (n_curves, 2))

    # per-frame sway of the tips, one phase and direction per clump
    sw_ph = rng.uniform(0, 2 * np.pi, n_clumps)
    sw_dir = rng.normal(size=(n_clumps, 3)) * np.array([1.0, 0.15, 0.6])
    sw_dir /= np.linalg.norm(sw_dir, axis=1, keepdims=True)
    sw_amp = rng.uniform(*look.sway, n_clumps)
    sway = [(sw_amp * (np.sin(0.9 * fi + sw_ph) - np.sin(sw_ph)))[:, None] * sw_dir   # frame 1 is the rest pose
            for fi in range(n_frames)]
    # B-spline curves cut inside their CVs where they bend round a shape: keep the CVs
    # further out when they are sparse (chord sag ~ seg^2 / 8r, r >= 5 cm here)
    seg = look.typical_length / (n_cvs - 1)
    root_w, tip_w = getattr(look, "width", (0.02, 0.004))
    extra = 1.5 * seg * seg / (8.0 * 5.0) + 0.5 * root_w    # a thick strand's surface clear too

    # The CVs, a block of curves at a time: every step is per CV or per curve, so the
    # blocks give the same numbers as one pass, without whole-groom temporaries (at
    # 12M CVs each would be 288 MB, and the page faults of allocating them dominated).
    frames = [np.empty((n_curves, n_cvs, 3)) for _ in range(n_frames)]
    block = max(1, CVS_PER_BLOCK // n_cvs)
    for a in range(0, n_curves, block):
        c = slice(a, min(a + block, n_curves))
        base = sample_polyline(guides[clump[c]], t * length_frac[c] * (sim_steps - 1))
        w = 1.0 - (1.0 - tip_tight[c]) * t ** 0.7                    # clump narrows to the tip
        frizz = (fr_vec[c, None, 0] * np.sin(fr_freq[c, :1] * np.pi * t + fr_ph[c, :1])[..., None]
                 + fr_vec[c, None, 1] * np.cos(fr_freq[c, 1:] * np.pi * t + fr_ph[c, 1:])[..., None])
        frizz = frizz * fr_amp[c] * (t ** 1.5)[..., None]
        rest = base + offset[c, None, :] * w[..., None] + frizz
        rest[:, 0] = roots[c]
        for fi in range(n_frames):
            disp = sway[fi][clump[c]][:, None, :] * (t ** 2)[..., None]
            pts = collide((rest + disp).reshape(-1, 3), extra)
            pts = pts.reshape(-1, n_cvs, 3)
            pts[:, 0] = roots[c]
            frames[fi][c] = pts

    widths = tip_w + (root_w - tip_w) * (1.0 - t[0]) ** 1.2          # root 0.02 -> tip 0.004 cm
    base_col = np.array(look.color)
    clump_tint = rng.normal(0, 0.035, (n_clumps, 1))
    col = base_col * (1.0 + clump_tint[clump] + rng.normal(0, 0.025, (n_curves, 1)))
    col = col + rng.normal(0, 0.01, (n_curves, 3))
    col = np.clip(col, 0.0, 1.0)
    return frames, np.tile(widths, n_curves), col, n_clumps


# --------------------------------------------------------------------------
# Fur on the ball (style fur)


def even_dirs(rng, count):
    """count unit directions spread evenly over the sphere: a golden-angle spiral,
    jittered by a quarter of the spacing."""
    i = np.arange(count) + 0.5
    y = 1.0 - 2.0 * i / count
    r = np.sqrt(np.maximum(1.0 - y * y, 0.0))
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    u = np.stack([r * np.cos(phi), y, r * np.sin(phi)], axis=1)
    u = u + rng.normal(0.0, 0.25 * np.sqrt(4.0 * np.pi / count), u.shape)
    return u / np.linalg.norm(u, axis=1, keepdims=True)


def smooth_field(rng, dirs, waves, freq):
    """A smooth random vector field at unit directions (N, 3): a sum of `waves` plane
    waves of about `freq` radians per unit length; components of order 1."""
    k = rng.normal(size=(waves, 3)) * freq
    amp = rng.normal(size=(waves, 3)) / np.sqrt(waves)
    ph = rng.uniform(0.0, 2.0 * np.pi, waves)
    return np.sin(dirs @ k.T + ph) @ amp


def tangential(v, n):
    """The part of v (N, 3) across the unit normals n (N, 3)."""
    return v - np.sum(v * n, axis=-1, keepdims=True) * n


def build_fur(rng, n_curves, n_cvs, n_frames):
    """Short curly fur rooted evenly over BALL; same returns as build_hair (no clumps:
    neighbours lean, curl and sway alike through smooth fields, so the fur forms locks)."""
    n = even_dirs(rng, n_curves)                                  # = the ball's normals
    roots = BALL.surface(n) + ROOT_LIFT * n
    u = np.linspace(0.0, 1.0, n_cvs)                              # CV index, 0..1
    # The CVs spread out toward the tip (u^2), so the curve, which starts and ends about
    # a CV span inside its end CVs, starts close to the skin; scaled so the curve's end
    # is `length` out from the root.
    prof = u ** 2
    prof = prof / ((prof[-3] + 4.0 * prof[-2] + prof[-1]) / 6.0)
    length = rng.uniform(1.5, 3.0, (n_curves, 1, 1))
    # lay: leaning along a smooth flow over the ball, a little downhill; at most 1
    lay = tangential(0.9 * smooth_field(rng, n, 8, 2.0) + 0.35 * GRAVITY, n)
    lay /= np.maximum(1.0, np.linalg.norm(lay, axis=1, keepdims=True))
    axis = n[:, None, :] * prof[None, :, None] + 0.6 * lay[:, None, :] * (prof ** 2)[None, :, None]
    # curl: a helix round the root normal, in step with the neighbours (phase, handedness)
    curl = smooth_field(rng, n, 8, 3.0)
    phase = np.arctan2(curl[:, 1], curl[:, 0]) + rng.normal(0.0, 0.4, n_curves)
    hand = np.where(curl[:, 2] > 0.0, 1.0, -1.0)
    turns = rng.uniform(1.0, 1.5, n_curves)
    dang = np.minimum(2.0 * np.pi * turns / (n_cvs - 1), np.radians(100.0))   # per CV span
    # a cubic B-spline whose CVs lie on a circle, dang apart, runs at (2 + cos dang) / 3
    # of its radius: author the CVs further out so the curve gets the radius
    radius = rng.uniform(0.15, 0.3, n_curves) * 3.0 / (2.0 + np.cos(dang))
    ang = phase[:, None] + hand[:, None] * dang[:, None] * np.arange(n_cvs)[None, :]
    ref = np.where(np.abs(n[:, 1:2]) < 0.9, np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0]))
    e1 = np.cross(n, ref)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(n, e1)
    rad = radius[:, None] * np.minimum(1.0, 3.0 * u)[None, :]     # grows from 0 at the root
    helix = rad[..., None] * (np.cos(ang)[..., None] * e1[:, None, :]
                              + np.sin(ang)[..., None] * e2[:, None, :])
    rest = roots[:, None, :] + length * axis + helix
    rest[:, 0] = roots

    # per-frame sway of the tips, smooth over the ball
    sw_dir = tangential(smooth_field(rng, n, 6, 1.5), n)
    sw_ph = np.pi * smooth_field(rng, n, 4, 1.0)[:, 0]
    sw_amp = rng.uniform(0.1, 0.25, n_curves)[:, None] * sw_dir    # cm at the tip
    frames = []
    for fi in range(n_frames):
        s = np.sin(1.1 * fi + sw_ph) - np.sin(sw_ph)                    # frame 1 is the rest pose
        disp = (s[:, None] * sw_amp)[:, None, :] * (u ** 2)[None, :, None]
        pts = collide((rest + disp).reshape(-1, 3), 0.0, BALL_ONLY)
        pts = pts.reshape(n_curves, n_cvs, 3)
        pts[:, 0] = roots
        frames.append(pts)

    widths = 0.003 + (0.012 - 0.003) * (1.0 - u) ** 1.2              # root 0.012 -> tip 0.003
    base_col = np.array(FUR_COLOR)
    col = base_col * (1.0 + 0.08 * curl[:, 2:3] + rng.normal(0, 0.03, (n_curves, 1)))
    col = col + rng.normal(0, 0.01, (n_curves, 3))
    col = np.clip(col, 0.0, 1.0)
    return frames, np.tile(widths, n_curves), col, 0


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
# Scene pieces shared by the styles


def new_stage(n_frames, documentation):
    """An empty stage (centimetres, Y up, frames 1..n_frames at 24 fps) with /World as
    the default prim and /World/Looks; returns the stage and the Looks path."""
    stage = Usd.Stage.CreateInMemory("groom.usda")
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 0.01)
    stage.SetStartTimeCode(1)
    stage.SetEndTimeCode(n_frames)
    stage.SetFramesPerSecond(24)
    stage.SetTimeCodesPerSecond(24)
    stage.SetMetadata("renderSettingsPrimPath", "/Render/Settings")
    stage.GetRootLayer().documentation = documentation
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    return stage, UsdGeom.Scope.Define(stage, "/World/Looks").GetPath()


def head_turn(ph):
    """Head turn (Y) and tilt (X, Z) in degrees, ph 0..1 over the shot."""
    turn = 9.0 * np.sin(np.pi * ph) - 3.0 * ph
    tilt = 4.0 * np.sin(0.5 * np.pi * ph)
    roll = -2.5 * np.sin(np.pi * ph)
    return tilt, turn, roll


def ball_roll(ph):
    """The ball's slight roll and spin in degrees, ph 0..1 over the shot."""
    return 3.0 * np.sin(0.5 * np.pi * ph), 12.0 * ph, 2.0 * np.sin(np.pi * ph)


def define_character(stage, pivot, n_frames, angles):
    """/World/Character: an Xform rotating by angles(ph) (X, Y, Z degrees) about pivot."""
    char = UsdGeom.Xform.Define(stage, "/World/Character")
    piv = char.AddTranslateOp(opSuffix="pivot")
    piv.Set(Gf.Vec3d(*pivot))
    rot = char.AddRotateXYZOp()
    char.AddTranslateOp(opSuffix="pivot", isInverseOp=True)
    for fi in range(n_frames):
        ph = fi / max(n_frames - 1, 1)
        rot.Set(Gf.Vec3f(*(float(round(v, 4)) + 0.0 for v in angles(ph))), Usd.TimeCode(fi + 1))
    return char


def define_hair(stage, path, frames, widths, colors, material):
    """The groom as one cubic B-spline BasisCurves: frames, a list of (curves, CVs, 3)
    per frame 1.., vertex widths, uniform displayColor and id."""
    n_curves, n_cvs = frames[0].shape[:2]
    hair = UsdGeom.BasisCurves.Define(stage, path)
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
        flat = pts.reshape(-1, 3)
        out = np.empty(flat.shape, np.float32)
        lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
        for a in range(0, len(flat), CVS_PER_BLOCK):      # in blocks: no whole-groom temporaries
            qb = q(flat[a:a + CVS_PER_BLOCK], 0.01)
            out[a:a + CVS_PER_BLOCK] = qb
            lo, hi = np.minimum(lo, qb.min(axis=0)), np.maximum(hi, qb.max(axis=0))
        pattr.Set(Vt.Vec3fArray.FromNumpy(out), Usd.TimeCode(fi + 1))
        eattr.Set(extent_of(np.stack([lo, hi]), widths), Usd.TimeCode(fi + 1))
    pv = UsdGeom.PrimvarsAPI(hair.GetPrim())
    dc = pv.CreatePrimvar("displayColor", Sdf.ValueTypeNames.Color3fArray, UsdGeom.Tokens.uniform)
    dc.Set(vec3f(q(colors, 0.001)))
    ids = pv.CreatePrimvar("id", Sdf.ValueTypeNames.IntArray, UsdGeom.Tokens.uniform)
    ids.Set(Vt.IntArray.FromNumpy(np.arange(n_curves, dtype=np.int32)))
    UsdShade.MaterialBindingAPI.Apply(hair.GetPrim()).Bind(material)
    return hair


def define_camera(stage, eye, target, focus):
    """/World/Camera: static, 50 mm, 16:9 (matches 1920x1080), from eye at target."""
    cam = UsdGeom.Camera.Define(stage, "/World/Camera")
    cam.CreateProjectionAttr(UsdGeom.Tokens.perspective)
    cam.CreateFocalLengthAttr(50.0)
    cam.CreateHorizontalApertureAttr(36.0)
    cam.CreateVerticalApertureAttr(20.25)          # 16:9, matches 1920x1080
    cam.CreateClippingRangeAttr(Gf.Vec2f(1.0, 10000.0))
    cam.CreateFocusDistanceAttr(focus)
    cam.CreateFStopAttr(0.0)
    cam.AddTransformOp().Set(look_at(eye, target))
    return cam


def define_lights(stage):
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


def define_render_settings(stage, cam):
    UsdGeom.Scope.Define(stage, "/Render")
    rs = UsdRender.Settings.Define(stage, "/Render/Settings")
    rs.CreateResolutionAttr(Gf.Vec2i(1920, 1080))
    rs.CreatePixelAspectRatioAttr(1.0)
    rs.CreateCameraRel().SetTargets([cam.GetPath()])


# --------------------------------------------------------------------------
# The styles


def head_and_shoulders(stage, looks, rng, n_curves, n_cvs, n_frames, look):
    """Styles head and long: materials, the turning character with head and torso, and
    the hair data. Returns (frames, widths, colors, hair material), the meshes' quad
    counts and the number of clumps."""
    skin = preview_material(stage, looks.AppendChild("Skin"), (0.82, 0.60, 0.48), 0.55)
    shirt = preview_material(stage, looks.AppendChild("Shirt"), (0.16, 0.32, 0.44), 0.8)
    hair_mat = preview_material(stage, looks.AppendChild("Hair"), look.color, 0.35)
    define_character(stage, NECK_PIVOT, n_frames, head_turn)
    _, head_faces = define_mesh(stage, "/World/Character/Head", HEAD, 16, (0.82, 0.60, 0.48), skin)
    _, torso_faces = define_mesh(stage, "/World/Character/Torso", TORSO, 14, (0.16, 0.32, 0.44), shirt)
    frames, widths, colors, n_clumps = build_hair(rng, n_curves, n_cvs, n_frames, look)
    return (frames, widths, colors, hair_mat), dict(Head=head_faces, Torso=torso_faces), n_clumps


def ball_with_fur(stage, looks, rng, n_curves, n_cvs, n_frames, look=None):
    """Style fur: as head_and_shoulders, for the rolling ball and its fur (no clumps)."""
    skin = preview_material(stage, looks.AppendChild("Skin"), BALL_SKIN, 0.6)
    hair_mat = preview_material(stage, looks.AppendChild("Hair"), FUR_COLOR, 0.45)
    define_character(stage, BALL_CENTER, n_frames, ball_roll)
    _, ball_faces = define_mesh(stage, "/World/Character/Ball", BALL, 16, BALL_SKIN, skin)
    frames, widths, colors, _ = build_fur(rng, n_curves, n_cvs, n_frames)
    return (frames, widths, colors, hair_mat), dict(Ball=ball_faces), 0


STYLES = {
    "head": SimpleNamespace(
        subject=head_and_shoulders, look=HEAD_LOOK, cvs=24,
        camera=((110.0, 163.0, -165.0), (0.0, 134.0, -4.0), 200.0),  # behind, 3/4: head, shoulders
        doc="hairgi example groom: head and shoulders with %d clumped long-hair curves "
            "(cubic bspline, %d CVs each), %d frames, seed %d. Written by examples/make_groom.py; "
            "centimetres, Y up."),
    "long": SimpleNamespace(
        subject=head_and_shoulders, look=LONG_LOOK, cvs=24,
        camera=((125.0, 158.0, -190.0), (0.0, 124.0, -4.0), 227.0),  # behind, 3/4: down to the tips
        doc="hairgi example groom (--style long): head and shoulders with %d loosely clumped, "
            "straight long-hair curves falling past the shoulders (cubic bspline, %d CVs each), "
            "%d frames, seed %d. Written by examples/make_groom.py; centimetres, Y up."),
    "locks": SimpleNamespace(
        subject=head_and_shoulders, look=LOCKS_LOOK, cvs=24, curves=400,
        camera=((120.0, 158.0, -180.0), (0.0, 128.0, -4.0), 215.0),  # behind, 3/4
        doc="hairgi example groom (--style locks): head and shoulders with %d thick locks "
            "(0.9 cm wide at the root, about their spacing; cubic bspline, %d CVs each), %d frames, "
            "seed %d. Written by examples/make_groom.py; centimetres, Y up."),
    "fur": SimpleNamespace(
        subject=ball_with_fur, look=None, cvs=6,
        camera=((55.0, 40.0, 72.0), (0.0, 10.0, 0.0), 95.0),         # the ball, front right above
        doc="hairgi example groom (--style fur): a 10 cm ball with %d short curly fur curves "
            "(cubic bspline, %d CVs each), %d frames, seed %d. Written by examples/make_groom.py; "
            "centimetres, Y up."),
}


def build_stage(n_curves, n_cvs, n_frames, seed, style="head"):
    spec = STYLES[style]
    rng = np.random.default_rng(seed)
    stage, looks = new_stage(n_frames, spec.doc % (n_curves, n_cvs, n_frames, seed))
    hair, meshes, n_clumps = spec.subject(stage, looks, rng, n_curves, n_cvs, n_frames, spec.look)
    define_hair(stage, "/World/Character/Hair", *hair)
    cam = define_camera(stage, *spec.camera)
    define_lights(stage)
    define_render_settings(stage, cam)
    info = dict(style=style, curves=n_curves, cvs=n_cvs, frames=n_frames, clumps=n_clumps,
                meshes=meshes)
    return stage, info


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", help="output layer (.usda; .usdc or .usd also work)")
    ap.add_argument("--style", choices=list(STYLES), default="head",
                    help="head (default): the bundled example; long: long straight hair; "
                         "locks: 400 thick locks; fur: short curly fur on a ball (meant for "
                         "--curves 20000)")
    ap.add_argument("--curves", type=int, default=None,
                    help="number of curves (default 3000; 400 for --style locks)")
    ap.add_argument("--cvs", "--cvs-per-curve", dest="cvs_per_curve", type=int, default=None,
                    help="CVs per curve, at least 4 (default 24; 6 for --style fur)")
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--seed", type=int, default=7)
    a = ap.parse_args(argv)
    n_cvs = STYLES[a.style].cvs if a.cvs_per_curve is None else a.cvs_per_curve
    if a.curves is None:
        a.curves = getattr(STYLES[a.style], "curves", 3000)
    if a.curves < 1:
        ap.error("--curves must be at least 1")
    if n_cvs < 4:
        ap.error("--cvs must be at least 4 (cubic bspline)")
    if a.frames < 1:
        ap.error("--frames must be at least 1")
    t0 = time.perf_counter()
    stage, info = build_stage(a.curves, n_cvs, a.frames, a.seed, a.style)
    d = os.path.dirname(os.path.abspath(a.out))
    os.makedirs(d, exist_ok=True)
    if not stage.GetRootLayer().Export(a.out):
        sys.exit("failed to write %s" % a.out)
    clumps = " (%d clumps)" % info["clumps"] if info["clumps"] else ""
    meshes = " + ".join("%s %d" % kv for kv in info["meshes"].items())
    print("wrote %s (style %s): %d curves x %d CVs%s, %d frames, %s quads, %.1f MB in %.1fs"
          % (a.out, info["style"], info["curves"], info["cvs"], clumps, info["frames"], meshes,
             os.path.getsize(a.out) / 1e6, time.perf_counter() - t0))


if __name__ == "__main__":
    main()
