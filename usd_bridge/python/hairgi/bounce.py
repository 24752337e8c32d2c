"""Ray-traced one-bounce colour bleeding: the ground truth of hairgi's ``indirect``.

What hairgi writes as ``primvars:indirect`` (``src/gi/integrate.rs``): the
cosine-weighted mean, over the receiver's hemisphere, of the outgoing radiance
of whatever surfel the direction meets first, that radiance being the
surfel's one-bounce radiosity ``albedo · E_direct / π`` (``src/gi/direct.rs``:
the irradiance from the scene's lights with shadows). That is
``E_indirect / π``, linear RGB, the dome light's own radiance left out (it is
``hairgi:environment``), one bounce (the bake has no more).

The truth estimates the same with rays, on either backend of ``hairgi verify``
(:class:`hairgi.native_curves.NativeCurvesScene`: Embree's round curves;
:class:`hairgi.groundtruth.GroundTruthScene`: triangle tubes):

1. from each receiver, the cosine-distributed rays of its AO (the same
   directions, origins and pass-through rules); a ray that meets nothing
   gives 0;
2. at its first hit, the hit's outgoing diffuse radiance
   ``albedo / π · E(hit, normal)``: a strand hit is a Lambertian round strand
   (normal = the round surface's normal at the hit, albedo = the prim's
   ``displayColor`` there, else the bake's grey 0.18); a mesh hit, the face
   normal turned towards the ray, albedo = the bake's per-vertex albedo
   interpolated (material ``diffuseColor``, else ``displayColor``);
3. ``E`` from the lights the bake reads (``hairgi.usd_io.read_light``: colour
   × intensity × 2^exposure) by the bake's formulas, each with
   ``light_samples`` shadow rays per hit against the whole scene: a
   DistantLight gives ``color · cos`` (uniform over its cone of ``angle``), a
   SphereLight ``color · Ω · cos`` over its cone (``color · π`` inside it),
   a DomeLight ``π · color`` over cosine directions; shadow rays start
   ``bias`` off the hit along its normal, and pass through strands they
   leave (as the AO rays do).

Per receiver the estimate is the mean over its K rays of that radiance; its
standard error the per-channel standard deviation / √K. The light samples are
hashed from (seed, the receiver's stream id, light, ray), so a receiver sees
the same samples on every frame.

A textured DomeLight is not read by the truth (:class:`Unsupported`).
"""

from __future__ import annotations

import math

import numpy as np
from pxr import Usd, UsdGeom, UsdLux

from . import groundtruth as gt


class Unsupported(ValueError):
    """The scene has a light the indirect truth cannot model (the message says which)."""


def read_lights(stage, time):
    """The lights of ``stage`` at ``time`` as the bake reads them: a list of
    dicts (``usd_io.read_light``), visible, active, default / render purpose.
    Raises :class:`Unsupported` for a textured dome."""
    from .usd_io import read_light

    out = []
    predicate = Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate)
    it = iter(Usd.PrimRange.Stage(stage, predicate))
    for prim in it:
        if prim.IsA(UsdGeom.Imageable):
            img = UsdGeom.Imageable(prim)
            if img.GetVisibilityAttr().Get(time) == UsdGeom.Tokens.invisible or \
                    img.GetPurposeAttr().Get() in (UsdGeom.Tokens.guide, UsdGeom.Tokens.proxy):
                it.PruneChildren()
                continue
        if prim.HasAPI(UsdLux.LightAPI) or prim.IsA(UsdLux.BoundableLightBase) or prim.IsA(UsdLux.NonboundableLightBase):
            light = read_light(prim, time, [])
            if light is None:
                continue
            # A texture that could not be read left the light untextured, as
            # the bake uses it (usd_io warns); one that was read is not modelled.
            if light["kind"] == "dome" and light.get("texture") is not None:
                raise Unsupported(f"{light['name']}: a textured DomeLight is not modelled by the indirect truth")
            out.append(light)
    return out


def _unit(v):
    v = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(v)
    return v / n if n > 0 else v


def _cone(axis, cos_max, u1, u2):
    """Directions uniform in solid angle within the cone about unit ``axis``
    (one per uniform pair), (N, 3)."""
    cos_t = 1.0 - u1 * (1.0 - cos_max)
    sin_t = np.sqrt(np.maximum(0.0, 1.0 - cos_t * cos_t))
    phi = 2 * np.pi * u2
    ax = np.broadcast_to(np.asarray(axis, dtype=np.float64).reshape(-1, 3), (len(u1), 3))
    t, s = gt.orthonormal_basis(ax)
    return ax * cos_t[:, None] + (t * np.cos(phi)[:, None] + s * np.sin(phi)[:, None]) * sin_t[:, None]


def _cosine(normals, u1, u2):
    r = np.sqrt(u1)
    phi = 2 * np.pi * u2
    z = np.sqrt(np.maximum(0.0, 1 - u1))
    t, s = gt.orthonormal_basis(normals)
    return normals * z[:, None] + (t * (r * np.cos(phi))[:, None] + s * (r * np.sin(phi))[:, None])


def irradiance(scene, lights, pos, normal, bias, keys, seed=0, light_samples=1, origin=None):
    """Irradiance (N, 3) at points ``pos`` (relative to the scene's origin)
    about unit ``normal``, from ``lights`` (:func:`read_lights`), with
    ``light_samples`` shadow rays per light and point through
    ``scene.shadow``; ``keys`` (N,) uint64 per point fix its samples.
    ``origin``: the scene's origin (world), to place sphere lights."""
    n_pts = len(pos)
    e = np.zeros((n_pts, 3))
    if n_pts == 0:
        return e
    o = pos + bias * normal
    origin = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64)
    ns = max(1, int(light_samples))
    for li, light in enumerate(lights):
        color = np.asarray(light["color"], dtype=np.float64)
        if not np.any(color > 0):
            continue
        u1, u2 = gt.uniform_pairs(gt.stream_id(np.asarray(keys, dtype=np.uint64), np.uint64(0xB0C0 + li)), ns, seed)
        acc = np.zeros(n_pts)
        acc3 = np.zeros((n_pts, 3))
        kind = light["kind"]
        if kind == "distant":
            ldir = -_unit(light["direction"])
            if not np.any(ldir):
                continue
            half = 0.5 * math.radians(float(light.get("angle", 0.0)))
            for j in range(ns):
                if half <= 0:
                    d = np.broadcast_to(ldir, (n_pts, 3))
                else:
                    d = _cone(ldir, math.cos(min(half, 0.5 * math.pi)), u1[:, j], u2[:, j])
                c = np.einsum("ij,ij->i", normal, d)
                lit = c > 0
                if lit.any():
                    vis = scene.shadow(o[lit], d[lit], np.inf)
                    acc[np.nonzero(lit)[0]] += c[lit] * vis
                if half <= 0:
                    acc *= ns  # a point light direction: one shadow ray is exact
                    break
            e += color[None, :] * (acc / ns)[:, None]
        elif kind == "sphere":
            r = max(float(light.get("radius", 0.0)), 0.0)
            to = (np.asarray(light["position"], dtype=np.float64) - origin)[None, :] - o
            dist = np.linalg.norm(to, axis=1)
            inside = dist <= r
            e[inside] += color * math.pi
            if r == 0.0:
                continue
            out = ~inside
            axis = to / np.maximum(dist, 1e-300)[:, None]
            cos_max = np.sqrt(np.maximum(0.0, 1.0 - (r / np.maximum(dist, 1e-300)) ** 2))
            omega = 2 * np.pi * (1.0 - cos_max)
            for j in range(ns):
                d = _cone(axis, cos_max, u1[:, j], u2[:, j])
                c = np.einsum("ij,ij->i", normal, d)
                lit = out & (c > 0)
                if lit.any():
                    vis = scene.shadow(o[lit], d[lit], (dist - r)[lit])
                    acc[np.nonzero(lit)[0]] += c[lit] * vis
            e += color[None, :] * (omega * acc / ns)[:, None]
        elif kind == "dome":
            for j in range(ns):
                d = _cosine(normal, u1[:, j], u2[:, j])
                vis = scene.shadow(o, d, np.inf)
                acc3 += color[None, :] * vis[:, None]
            e += acc3 * (math.pi / ns)
    return e


def indirect(scene, lights, points, normals, n_rays, seed=0, bias=None, max_distance=None, stream_ids=None,
             exclude=None, reference=None, light_samples=1, grey=False):
    """One-bounce indirect (hairgi's ``indirect``: E_indirect / π, RGB) at
    ``points`` (world, (N, 3)) about unit ``normals``, with the rays of
    ``scene.ambient_occlusion`` (same arguments). Returns ``(indirect (N, 3),
    stderr (N, 3))``, and with ``grey`` also the standard error (N,) of the
    mean of the three channels; NaN rows for a zero normal."""
    p, nrm, valid, k, sid = gt.ao_inputs(points, normals, n_rays, stream_ids)
    if bias is None:
        bias = scene.default_bias
    n_pts = len(p)
    mean = np.zeros((n_pts, 3))
    se = np.zeros((n_pts, 3))
    se_grey = np.zeros(n_pts)
    per_batch = max(1, (1 << 20) // k)
    for a in range(0, n_pts, per_batch):
        b = min(n_pts, a + per_batch)
        u1, u2 = gt.uniform_pairs(sid[a:b], k, seed)
        ref = None if reference is None else np.asarray(reference, dtype=np.float64).reshape(-1, 3)[a:b]
        d = gt.cosine_directions(nrm[a:b], u1, u2, ref).reshape(-1, 3)
        o = np.repeat(p[a:b] - scene.origin + bias * nrm[a:b], k, axis=0).astype(np.float32)
        ex = None if exclude is None else tuple(np.asarray(x)[a:b] for x in exclude)
        hits = scene.first_hits(o, d, per=k, max_distance=max_distance, exclude=ex)
        radiance = np.zeros((len(o), 3))
        hi = np.nonzero(hits.hit)[0]
        if len(hi):
            # A ray's light samples: keyed by (receiver's stream, ray index).
            keys = gt.stream_id(np.repeat(sid[a:b], k)[hi], (hi % k).astype(np.uint64) + np.uint64(1 << 40))
            e = irradiance(scene, lights, hits.pos[hi], hits.normal[hi], bias, keys, seed=seed,
                           light_samples=light_samples, origin=scene.origin)
            radiance[hi] = hits.albedo[hi] * e / math.pi
        rr = radiance.reshape(b - a, k, 3)
        mean[a:b] = rr.mean(axis=1)
        se[a:b] = rr.std(axis=1) / math.sqrt(k)
        se_grey[a:b] = rr.mean(axis=2).std(axis=1) / math.sqrt(k)
    mean[~valid] = np.nan
    se[~valid] = np.nan
    se_grey[~valid] = np.nan
    return (mean, se, se_grey) if grey else (mean, se)
