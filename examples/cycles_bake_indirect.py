"""Bake the meshes' one-bounce indirect diffuse in Blender's Cycles and compare it with hairgi's ``indirect``.

An independent check of hairgi's mesh ``primvars:indirect`` (issue 23): Cycles, a path tracer
that shares no code with hairgi, bakes the same quantity at every mesh vertex, and this script
compares it with the bake and, where the project's ``.venv`` can run it, with ``hairgi verify``'s
ray-traced one bounce at every vertex (the native Embree truth)::

    .venv/bin/hairgi bake groom.usdc --out gi.usdc --no-fade --no-progress
    .venv-blender/bin/python examples/cycles_bake_indirect.py gi.usdc --json cycles.json

What it does (``docs/verify.md``, "Colour bleeding against Cycles", has the numbers):

1. imports the bake's output layer (it sublayers the scene) with Blender's own USD importer at
   ``--frame``, as ``examples/render_cycles.py`` does, but in the stage's own units (no
   ``metersPerUnit`` scale: the lights do not care) and moved so the meshes are centred on the
   origin: Cycles bakes a vertex at a point nudged towards each triangle's centre by
   1e-4 x max(|P|, 1) scene units, 0.015 cm at the example's 1.5 m from the origin, about a
   hair's width; centred, below 0.003 cm. An animated mesh is frozen at the frame. Hides the
   ``/HairGI`` points;
2. hands Cycles the hair as it is in USD: Cycles renders a Curves object's *control points* as a
   Catmull-Rom spline (``intern/cycles/blender/curves.cpp``), so the imported B-spline (a NURBS of
   order 4) would pass through its CVs, not where the curve is. Each curve is evaluated from the
   USD prim (points, basis, wrap, widths at the frame) at ``--points-per-segment`` points per
   segment and given to Cycles as a polyline of round cones (``POLY`` curves render as
   ``CURVE_THICK_LINEAR``), radius = width / 2 (``--hair-geometry imported`` keeps the import);
3. gives the hair and every mesh a Diffuse BSDF of the albedo hairgi reads (the bound
   UsdPreviewSurface ``diffuseColor``, else a constant ``displayColor``); the world is the
   DomeLight's colour x intensity x 2^exposure, each DistantLight a sun of colour, strength
   intensity x 2^exposure (irradiance at normal incidence, what hairgi's ``E = color cos``
   means: the sun's ``normalize`` on) and angular diameter ``angle`` (hairgi's cone), whatever
   the importer made of them (Blender 5.0.1: 4 x the intensity, twice the angle, ``normalize``
   off, with which Cycles takes the strength as the disc's radiance; the JSON's ``lights`` says);
4. bakes with Cycles, light paths limited to one bounce (``max_bounces = diffuse_bounces = 1``,
   no clamping), ``DIFFUSE`` with ``pass_filter = {'INDIRECT'}`` (no ``COLOR``: the light arriving,
   not multiplied by the receiver's albedo, i.e. E_indirect / pi at a white receiver, hairgi's
   ``indirect``) into a float colour attribute on the CORNER domain of each mesh; a vertex's value
   is the mean over its corners (Blender's own rule for the POINT domain). The corners of a vertex
   share Cycles' seed (the vertex index), so their spread is not the noise: the bake runs as two
   halves of ``--samples`` with independent seeds, the value is their mean and the noise half
   their difference. Two more bakes check the light units, ``DIFFUSE`` ``{'DIRECT'}`` with the
   sun alone and with the dome alone (``--direct-samples``);
5. maps Blender's vertices back to the USD points (by position; the importer keeps their order)
   and compares, on the mean of R, G, B, per mesh prim: hairgi against Cycles, the native truth
   against Cycles, hairgi against the truth (mean of each, MAE, relative MAE = MAE / the second's
   mean, bias, RMS, correlation, per-decile means by Cycles' value), and the direct light:
   Cycles' sun against the truth's shadowed ``E_sun / pi``, Cycles' dome against the truth's and
   against ``primvars:hairgi:environment``.

The native truth runs in the project's ``.venv`` (``--hairgi-python``, default
``<repo>/.venv/bin/python``; bpy needs its own venv): this file, run there with
``--truth-helper OUT.npz``, computes per vertex what ``hairgi verify`` computes at its sampled
vertices (``hairgi.bounce.indirect`` with the same normals, rays, bias and seed) plus the direct
light per light (``hairgi.bounce.irradiance``). ``--no-truth`` skips it.

Prints a table; ``--json PATH`` writes every number (``"format": "hairgi.cycles_bake/1"``),
``--arrays PATH.npz`` the per-vertex values (keys ``<prim path with | for />::<name>``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
FORMAT = "hairgi.cycles_bake/1"


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("layer", help="the bake's output layer (it sublayers the scene)")
    p.add_argument("--input", help="the scene that was baked (default: the layer's first sublayer)")
    p.add_argument("--json", metavar="PATH", help="write every number here (written atomically)")
    p.add_argument("--arrays", metavar="NPZ", help="also write the per-vertex values (USD point order) as .npz")
    p.add_argument("--frame", type=float, help="frame (default: the stage's startTimeCode, else 1)")
    p.add_argument("--samples", type=int, default=1024,
                   help="Cycles samples per mesh corner of the indirect bake, as two halves of independent seeds "
                        "(default: 1024)")
    p.add_argument("--direct-samples", type=int, default=64,
                   help="Cycles samples per corner of the two direct-light bakes; 0 skips them (default: 64)")
    p.add_argument("--seed", type=int, default=0, help="Cycles' seed and the truth's (default: 0)")
    p.add_argument("--threads", type=int, default=0, help="Cycles threads, 0 = all cores (default: 0)")
    p.add_argument("--points-per-segment", type=int, default=4,
                   help="polyline points per curve segment handed to Cycles (default: 4)")
    p.add_argument("--hair-geometry", choices=("evaluated", "imported"), default="evaluated",
                   help="evaluated: the USD curves as polylines (default); imported: the importer's curves as they "
                        "are (Cycles reads their CVs as a Catmull-Rom spline)")
    p.add_argument("--bounces", type=int, default=1,
                   help="Cycles' diffuse bounces of the indirect bake (default: 1, hairgi's and the truth's one bounce; "
                        "0 must give nothing)")
    p.add_argument("--truth-rays", type=int, default=1024, help="rays per vertex of the native truth (default: 1024)")
    p.add_argument("--truth-light-samples", type=int, default=64,
                   help="shadow rays per light and vertex of the truth's direct light (default: 64)")
    p.add_argument("--no-truth", action="store_true", help="do not run the native truth")
    p.add_argument("--hairgi-python", default=os.path.join(ROOT, ".venv", "bin", "python"),
                   help="the Python with hairgi for the truth (default: <repo>/.venv/bin/python)")
    p.add_argument("--truth-helper", metavar="NPZ", help=argparse.SUPPRESS)
    return p.parse_args(argv)


def _input_of(layer_path, given):
    """The scene the layer sublayers (its first sublayer), unless given."""
    if given:
        return os.path.abspath(given)
    from pxr import Sdf

    layer = Sdf.Layer.FindOrOpen(layer_path)
    if layer is None or not layer.subLayerPaths:
        raise SystemExit(f"{layer_path}: no sublayer; pass --input SCENE")
    sub = layer.subLayerPaths[0]
    return os.path.normpath(os.path.join(os.path.dirname(layer_path), sub)) if not os.path.isabs(sub) else sub


# ---------------------------------------------------------------------------------------------
# The native truth, run in hairgi's .venv (``--truth-helper``).
# ---------------------------------------------------------------------------------------------

def truth_helper(args):
    """Per vertex of every mesh with ``primvars:ao`` in the layer: hairgi verify's one-bounce truth
    (grey and RGB, with standard errors) and each light's shadowed direct irradiance / pi."""
    import numpy as np
    from pxr import Usd

    from hairgi import bounce
    from hairgi import groundtruth as gt
    from hairgi import verify as hv

    t0 = time.perf_counter()
    layer = os.path.abspath(args.layer)
    out_stage = Usd.Stage.Open(layer)
    in_stage = Usd.Stage.Open(_input_of(layer, args.input))
    tc = Usd.TimeCode(args.frame)
    backend, fallback = hv.resolve_truth("auto")
    scene = hv._scene(backend, in_stage, tc)
    lights = bounce.read_lights(in_stage, tc)
    bias = scene.default_bias
    arrays = {}
    meta = {"backend": backend, "embree": hv._embree_version(backend), "fallback": fallback, "rays": args.truth_rays,
            "light_samples_direct": args.truth_light_samples, "bias": bias, "seed": args.seed,
            "lights": [{"name": l.get("name"), "kind": l["kind"], "color": list(map(float, l["color"])),
                        **({"direction": list(map(float, l["direction"])), "angle": float(l.get("angle", 0))}
                           if l["kind"] == "distant" else {})} for l in lights], "meshes": []}
    for m in hv.mesh_targets(out_stage):
        path = str(m.GetPath())
        if path not in scene.meshes:
            continue
        pw, tris, nrm, _ = scene.meshes[path]
        idx = np.nonzero(np.linalg.norm(nrm, axis=1) > 0)[0]
        sid = np.array([int(gt.stream_id(hv._hash_text(path), int(i))) for i in idx], dtype=np.uint64)
        edge = gt.vertex_edge(pw, tris)[idx]
        ti, tse, tse_grey = bounce.indirect(scene, lights, pw[idx], nrm[idx], args.truth_rays, seed=args.seed, bias=bias,
                                            stream_ids=sid, reference=edge, light_samples=1, grey=True)
        full = lambda a: np.full((len(pw),) + a.shape[1:], np.nan)  # noqa: E731
        key = path.replace("/", "|")
        arrays[f"{key}::indirect"] = full(ti)
        arrays[f"{key}::indirect"][idx] = ti
        arrays[f"{key}::indirect_se"] = full(tse_grey)
        arrays[f"{key}::indirect_se"][idx] = tse_grey
        arrays[f"{key}::normal"] = nrm
        for li, light in enumerate(lights):
            e = bounce.irradiance(scene, [light], pw[idx] - scene.origin, nrm[idx], bias, sid, seed=args.seed,
                                  light_samples=args.truth_light_samples, origin=scene.origin)
            arrays[f"{key}::direct{li}"] = full(e)
            arrays[f"{key}::direct{li}"][idx] = e / math.pi
        meta["meshes"].append({"prim": path, "n": int(len(idx))})
    if backend == "native":
        scene.close()
    meta["seconds"] = time.perf_counter() - t0
    arrays["meta"] = np.array(json.dumps(meta))
    tmp = f"{args.truth_helper}.tmp-{os.getpid()}.npz"
    np.savez(tmp, **arrays)
    os.replace(tmp, args.truth_helper)
    return 0


def run_truth(args, layer, frame):
    """Runs the truth helper in hairgi's Python; returns ({mesh path: {name: array}}, meta) or (None, reason)."""
    import numpy as np

    if not os.path.exists(args.hairgi_python):
        return None, f"{args.hairgi_python}: not found (make build)"
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "truth.npz")
        cmd = [args.hairgi_python, os.path.abspath(__file__), layer, "--truth-helper", out, "--frame", repr(frame),
               "--truth-rays", str(args.truth_rays), "--truth-light-samples", str(args.truth_light_samples),
               "--seed", str(args.seed)] + (["--input", args.input] if args.input else [])
        env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
        if proc.returncode != 0:
            return None, f"truth helper failed (exit {proc.returncode}): {proc.stderr.strip()[-2000:]}"
        with np.load(out) as z:
            meta = json.loads(str(z["meta"]))
            per = {}
            for k in z.files:
                if "::" in k:
                    path, name = k.split("::")
                    per.setdefault(path.replace("|", "/"), {})[name] = z[k]
    return per, meta


# ---------------------------------------------------------------------------------------------
# USD curves evaluated as polylines, for Cycles.
# ---------------------------------------------------------------------------------------------

def _cubic_weights(basis, t):
    import numpy as np

    t = np.asarray(t, dtype=np.float64)
    t2, t3 = t * t, t * t * t
    if basis == "bspline":
        w = [(1 - t) ** 3, 3 * t3 - 6 * t2 + 4, -3 * t3 + 3 * t2 + 3 * t + 1, t3]
        return np.stack(w, axis=-1) / 6.0
    if basis == "catmullRom":
        w = [-t3 + 2 * t2 - t, 3 * t3 - 5 * t2 + 2, -3 * t3 + 4 * t2 + t, t3 - t2]
        return np.stack(w, axis=-1) * 0.5
    mt = 1 - t  # bezier
    return np.stack([mt ** 3, 3 * mt * mt * t, 3 * mt * t * t, t3], axis=-1)


def _segments(ctype, basis, wrap, n):
    """CV indices (S, 4) or (S, 2) of each segment of a curve of n CVs (after phantoms), or None."""
    import numpy as np

    if ctype == "linear":
        if n < 2:
            return None
        s = np.arange(n if wrap == "periodic" else n - 1)
        return np.stack([s, (s + 1) % n], axis=1)
    step = 3 if basis == "bezier" else 1
    if wrap == "periodic":
        if n < 4 or n % step:
            return None
        s = np.arange(0, n, step)
        return (s[:, None] + np.arange(4)[None, :]) % n
    if n < 4 or (n - 4) % step:
        return None
    s = np.arange(0, n - 3, step)
    return s[:, None] + np.arange(4)[None, :]


def evaluated_hair(prim, time_code, per_segment):
    """The curves of a BasisCurves prim at ``time_code`` as polylines in its object space:
    (counts (C,), positions (P, 3), radii (P,), info)."""
    import numpy as np
    from pxr import UsdGeom

    curves = UsdGeom.BasisCurves(prim)
    pts = np.asarray(curves.GetPointsAttr().Get(time_code), dtype=np.float64)
    counts = np.asarray(curves.GetCurveVertexCountsAttr().Get(time_code), dtype=np.int64)
    ctype = str(curves.GetTypeAttr().Get())
    basis = str(curves.GetBasisAttr().Get()) if ctype == "cubic" else "linear"
    wrap = str(curves.GetWrapAttr().Get())
    widths = curves.GetWidthsAttr().Get(time_code)
    widths = np.asarray(widths, dtype=np.float64) if widths is not None and len(widths) else np.array([0.01])
    interp = str(curves.GetWidthsInterpolation())
    if len(widths) == 1:
        interp = "constant"
    pinned = wrap == "pinned" and ctype == "cubic" and basis in ("bspline", "catmullRom")
    eff_wrap = "nonperiodic" if wrap == "pinned" else wrap
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    out_counts, out_p, out_r = [], [], []
    skipped = 0
    n_seg_total = 0
    vary_at = 0
    for ci, (f, n) in enumerate(zip(first, counts)):
        cv = pts[f:f + n]
        if interp == "constant":
            wv = np.full(n, widths[0])
        elif interp == "uniform":
            wv = np.full(n, widths[ci] if ci < len(widths) else widths[-1])
        elif interp == "vertex":
            wv = widths[f:f + n]
        else:
            wv = None  # varying: per segment end, below
        if pinned and n >= 2:
            cv = np.vstack([2 * cv[0] - cv[1], cv, 2 * cv[-1] - cv[-2]])
            if wv is not None:
                wv = np.concatenate([[2 * wv[0] - wv[1]], wv, [2 * wv[-1] - wv[-2]]])
        seg = _segments(ctype, basis, eff_wrap, len(cv))
        if seg is None:
            skipped += 1
            continue
        k = per_segment if ctype == "cubic" else 1
        t = np.arange(k) / k
        if ctype == "cubic":
            w = _cubic_weights(basis, t)  # (k, 4)
            p = np.einsum("kj,sjd->skd", w, cv[seg]).reshape(-1, 3)
            end = np.einsum("j,jd->d", _cubic_weights(basis, np.array([1.0]))[0], cv[seg[-1]])
            if wv is not None:
                r = np.einsum("kj,sj->sk", w, wv[seg]).ravel()
                r_end = float(_cubic_weights(basis, np.array([1.0]))[0] @ wv[seg[-1]])
        else:
            p = cv[seg[:, 0]]
            end = cv[seg[-1, 1]]
            if wv is not None:
                r = wv[seg[:, 0]]
                r_end = float(wv[seg[-1, 1]])
        if wv is None:  # varying: one value per segment end, linear over the segment
            ns = len(seg)
            vv = widths[vary_at:vary_at + ns + 1]
            vary_at += ns + 1
            if len(vv) < ns + 1:
                vv = np.full(ns + 1, vv[-1] if len(vv) else 0.01)
            r = (vv[:-1, None] * (1 - t)[None, :] + vv[1:, None] * t[None, :]).ravel()
            r_end = float(vv[-1])
        n_seg_total += len(seg)
        out_p.append(np.vstack([p, end[None, :]]))
        out_r.append(np.concatenate([r, [r_end]]) * 0.5)
        out_counts.append(len(p) + 1)
    info = {"type": ctype, "basis": basis, "wrap": wrap, "widths": interp, "curves": int(len(counts)),
            "skipped": skipped, "segments": int(n_seg_total), "points_per_segment": per_segment if ctype == "cubic" else 1}
    if not out_counts:
        return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0), info
    return np.asarray(out_counts), np.vstack(out_p), np.concatenate(out_r), info


def replace_curves(ob, counts, positions, radii):
    """Replaces a Curves object's geometry with POLY curves (Cycles: round linear segments)."""
    import bpy
    import numpy as np

    new = bpy.data.hair_curves.new(ob.data.name + ".evaluated")
    new.add_curves([int(c) for c in counts])
    new.set_types(type="POLY")
    new.points.foreach_set("position", positions.astype(np.float32).ravel())
    rad = new.attributes.get("radius") or new.attributes.new("radius", "FLOAT", "POINT")
    rad.data.foreach_set("value", radii.astype(np.float32))
    ob.data = new
    for m in [m for m in ob.modifiers if m.type == "MESH_SEQUENCE_CACHE"]:
        ob.modifiers.remove(m)


# ---------------------------------------------------------------------------------------------
# Comparison statistics (the mean of R, G, B, as hairgi verify scores it).
# ---------------------------------------------------------------------------------------------

def compare(a, b, deciles_of=None):
    """``a`` against ``b`` (both (N,) greys): means, MAE, relative MAE and bias (to b's mean), RMS, r."""
    import numpy as np

    ok = np.isfinite(a) & np.isfinite(b)
    a, b = a[ok], b[ok]
    if not len(a):
        return {"n": 0}
    d = a - b
    mb = float(b.mean())
    out = {"n": int(len(a)), "mean_a": float(a.mean()), "mean_b": mb, "mae": float(np.abs(d).mean()),
           "bias": float(d.mean()), "rms": float(np.sqrt((d * d).mean())),
           "p95": float(np.percentile(np.abs(d), 95)),
           "rel_mae": float(np.abs(d).mean() / mb) if mb > 0 else None,
           "rel_bias": float(d.mean() / mb) if mb > 0 else None,
           "r": float(np.corrcoef(a, b)[0, 1]) if len(a) > 2 and a.std() > 0 and b.std() > 0 else None}
    return out


def deciles(key, columns):
    """Per decile of ``key`` (N,): the mean of each column; a scatter-ish summary."""
    import numpy as np

    ok = np.isfinite(key) & np.all([np.isfinite(c) for c in columns.values()], axis=0)
    order = np.argsort(key[ok], kind="stable")
    rows = []
    for part in np.array_split(order, 10):
        if not len(part):
            continue
        rows.append({name: float(col[ok][part].mean()) for name, col in columns.items()})
    return rows


# ---------------------------------------------------------------------------------------------
# Blender.
# ---------------------------------------------------------------------------------------------

def _light_of(prim, time_code):
    """(radiance colour x intensity x 2^exposure, angle in degrees or None) as hairgi reads a light."""
    from pxr import UsdLux

    light = UsdLux.LightAPI(prim)
    c = light.GetColorAttr().Get(time_code) or (1.0, 1.0, 1.0)
    k = (light.GetIntensityAttr().Get(time_code) or 0.0) * 2.0 ** (light.GetExposureAttr().Get(time_code) or 0.0)
    angle = None
    if prim.IsA(UsdLux.DistantLight):
        a = UsdLux.DistantLight(prim).GetAngleAttr().Get(time_code)
        angle = 0.53 if a is None else float(a)
    return [float(x) for x in c], float(k), angle


def _bake_corners(meshes, attr_name, pass_filter, samples, seed):
    """Bakes DIFFUSE with ``pass_filter`` into a new float CORNER colour attribute ``attr_name`` of
    each mesh object; returns {object name: (loops (L, 3) linear RGB, loop vertex indices (L,))}."""
    import bpy
    import numpy as np

    bpy.context.scene.cycles.samples = samples
    bpy.context.scene.cycles.seed = seed
    for ob in meshes:
        me = ob.data
        if me.color_attributes.get(attr_name) is not None:
            me.color_attributes.remove(me.color_attributes[attr_name])
        attr = me.color_attributes.new(attr_name, "FLOAT_COLOR", "CORNER")
        me.color_attributes.active_color = attr
    bpy.ops.object.select_all(action="DESELECT")
    for ob in meshes:
        ob.select_set(True)
    bpy.context.view_layer.objects.active = meshes[0]
    bpy.ops.object.bake(type="DIFFUSE", pass_filter=pass_filter, target="VERTEX_COLORS", use_clear=True, margin=0)
    out = {}
    for ob in meshes:
        me = ob.data
        attr = me.color_attributes[attr_name]
        vals = np.zeros(len(attr.data) * 4, dtype=np.float32)
        attr.data.foreach_get("color", vals)
        vi = np.zeros(len(me.loops), dtype=np.int64)
        me.loops.foreach_get("vertex_index", vi)
        out[ob.name] = (vals.reshape(-1, 4)[:, :3].astype(np.float64), vi)
    return out


def _per_vertex(loops, vi, n_vertices):
    """Mean over each vertex's corners (N, 3) (Blender's own POINT-domain rule), and the corner counts.
    The corners of a vertex are not independent samples: Cycles seeds them all with the vertex index."""
    import numpy as np

    cnt = np.bincount(vi, minlength=n_vertices).astype(np.float64)
    mean = np.zeros((n_vertices, 3))
    for ch in range(3):
        mean[:, ch] = np.bincount(vi, weights=loops[:, ch], minlength=n_vertices)
    mean /= np.maximum(cnt, 1)[:, None]
    mean[cnt == 0] = np.nan
    return mean, cnt


def _vertex_map(ob, usd_points, shift):
    """Blender vertex i -> USD point index, by position in object space (``shift``: what this script
    subtracted from the mesh data); and the largest offset."""
    import numpy as np

    me = ob.data
    co = np.zeros(len(me.vertices) * 3)
    me.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3) + shift
    if len(co) == len(usd_points):
        d = np.linalg.norm(co - usd_points, axis=1)
        if d.max() <= 1e-4 * max(1.0, float(np.abs(usd_points).max())):
            return np.arange(len(co)), float(d.max()), "same order"
    # Reordered or split: nearest USD point of each Blender vertex.
    idx = np.zeros(len(co), dtype=np.int64)
    dist = np.zeros(len(co))
    for a in range(0, len(co), 256):
        dd = ((co[a:a + 256, None, :] - usd_points[None, :, :]) ** 2).sum(axis=2)
        idx[a:a + 256] = dd.argmin(axis=1)
        dist[a:a + 256] = np.sqrt(dd.min(axis=1))
    return idx, float(dist.max()), "nearest point"


def _to_usd(values, vmap, n_usd):
    """Per-Blender-vertex values onto USD points (averaged where the importer split a point)."""
    import numpy as np

    out = np.zeros((n_usd, values.shape[1]))
    cnt = np.bincount(vmap, minlength=n_usd).astype(np.float64)
    for ch in range(values.shape[1]):
        out[:, ch] = np.bincount(vmap, weights=np.nan_to_num(values[:, ch]), minlength=n_usd)
    out /= np.maximum(cnt, 1)[:, None]
    out[cnt == 0] = np.nan
    return out


def _freeze_meshes(mesh_obs):
    """An animated mesh (the importer's cache modifier reads its points per frame) becomes its
    geometry at the current frame, so that what is baked, moved and mapped is that frame's."""
    import bpy

    depsgraph = bpy.context.evaluated_depsgraph_get()
    for ob in mesh_obs:
        caches = [m for m in ob.modifiers if m.type == "MESH_SEQUENCE_CACHE"]
        if not caches:
            continue
        frozen = bpy.data.meshes.new_from_object(ob.evaluated_get(depsgraph), preserve_all_data_layers=True,
                                                 depsgraph=depsgraph)
        for m in caches:
            ob.modifiers.remove(m)
        ob.data = frozen


def _recentre(scene, mesh_obs):
    """Moves the scene so that the meshes' bounding box is centred on the origin, and each mesh's data
    about its own centre (the object carrying the offset). Cycles bakes a vertex colour at a point
    nudged from the vertex towards its triangle's centre by 1e-4 x max(|P|, 1) scene units
    (``bake_offset_towards_center``, ``intern/cycles/kernel/integrator/init_from_bake.h``): at the
    example's 150 cm from the origin that is 0.015 cm, more than a hair's width. Centred, it is
    below 0.003 cm. Returns ({object name: the shift subtracted from its data}, the scene shift)."""
    import bpy
    import numpy as np
    from mathutils import Matrix, Vector

    if not mesh_obs:
        return {}, [0.0, 0.0, 0.0]
    bpy_pts = []
    for ob in mesh_obs:
        co = np.zeros(len(ob.data.vertices) * 3)
        ob.data.vertices.foreach_get("co", co)
        m = np.array(ob.matrix_world, dtype=np.float64)
        bpy_pts.append((m[:3, :3] @ co.reshape(-1, 3).T).T + m[:3, 3])
    allp = np.vstack(bpy_pts)
    centre = 0.5 * (allp.min(axis=0) + allp.max(axis=0))
    move = Matrix.Translation(Vector([-float(c) for c in centre]))
    for ob in scene.objects:
        if ob.parent is None:
            ob.matrix_world = move @ ob.matrix_world
    bpy.context.view_layer.update()
    shifts = {}
    for ob in mesh_obs:
        co = np.zeros(len(ob.data.vertices) * 3)
        ob.data.vertices.foreach_get("co", co)
        co = co.reshape(-1, 3)
        c = 0.5 * (co.min(axis=0) + co.max(axis=0)) if len(co) else np.zeros(3)
        mw = ob.matrix_world.copy()
        ob.data.transform(Matrix.Translation(Vector([-float(x) for x in c])))
        ob.matrix_world = mw @ Matrix.Translation(Vector([float(x) for x in c]))
        shifts[ob.name] = c
    bpy.context.view_layer.update()
    return shifts, centre.tolist()


def _round(x, nd=5):
    if isinstance(x, dict):
        return {k: _round(v, nd) for k, v in x.items()}
    if isinstance(x, list):
        return [_round(v, nd) for v in x]
    if isinstance(x, float):
        return float(f"{x:.{nd}g}")
    return x


def main(argv=None):
    args = parse_args(argv)
    if args.truth_helper:
        return truth_helper(args)
    t_start = time.perf_counter()
    import bpy
    import numpy as np

    sys.path.insert(0, HERE)
    import render_cycles as rc  # the import, materials and the albedo, as the Cycles render does them

    Usd, UsdGeom, UsdLux = rc._pxr()
    layer, stage, frame = rc.open_layer(args.layer, args.frame)
    tc = Usd.TimeCode(frame)

    truth, truth_meta = (None, "not run (--no-truth)") if args.no_truth else run_truth(args, layer, frame)
    if truth is None:
        print(f"cycles_bake_indirect: native truth: {truth_meta}", file=sys.stderr)

    t_import = time.perf_counter()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    # In the stage's own units (no metersPerUnit scale): lights do not care, and see _recentre.
    bpy.ops.wm.usd_import(filepath=layer, apply_unit_conversion_scale=False)
    scene = bpy.context.scene
    scene.frame_set(int(round(frame)))
    for ob in scene.objects:
        if ob.type == "POINTCLOUD":
            ob.hide_render = True  # the baked points are for looking up, not in the scene
    hair_obs = [ob for ob in scene.objects if ob.type == "CURVES"]
    mesh_obs = [ob for ob in scene.objects if ob.type == "MESH"]
    prims = {ob.name: rc._prim_of(stage, ob, ("BasisCurves", "Mesh")) for ob in hair_obs + mesh_obs}
    _freeze_meshes(mesh_obs)
    shifts, centre = _recentre(scene, mesh_obs)

    # Hair: the USD curves as polylines (Cycles reads CVs as Catmull-Rom), radius = width / 2.
    hair_info = []
    for ob in hair_obs:
        prim = prims[ob.name]
        entry = {"object": ob.name, "prim": str(prim.GetPath()) if prim else None, "geometry": args.hair_geometry}
        if prim is not None:
            imported = ob.data
            entry["imported"] = {"points": len(imported.points), "curves": len(imported.curves),
                                 "curve_type": int(imported.attributes["curve_type"].data[0].value)
                                 if imported.attributes.get("curve_type") else None}
            if args.hair_geometry == "evaluated":
                counts, pos, rad, info = evaluated_hair(prim, tc, args.points_per_segment)
                replace_curves(ob, counts, pos, rad)
                entry.update(info)
                entry["polyline_points"] = int(len(pos))
                entry["radius_min_max"] = [float(rad.min()), float(rad.max())] if len(rad) else None
        hair_info.append(entry)

    # Materials: a Diffuse BSDF of hairgi's albedo on the hair and on every mesh.
    albedo = {}
    for ob in hair_obs + mesh_obs:
        prim = prims[ob.name]
        albedo[ob.name] = rc._albedo(prim, tc) if prim is not None else (0.5, 0.5, 0.5)
        rc._assign(ob, rc.baked_material(f"{ob.name}.diffuse", albedo[ob.name], use_bake=False))

    # Lights as hairgi reads them: the dome as the world, each DistantLight a sun.
    world = bpy.data.worlds.new("Dome")
    world.use_nodes = True
    bg = world.node_tree.nodes["Background"]
    bg.inputs["Strength"].default_value = 0.0
    lights = []
    for prim in stage.Traverse():
        if prim.IsA(UsdLux.DomeLight):
            c, k, _ = _light_of(prim, tc)
            bg.inputs["Color"].default_value = (*c, 1.0)
            bg.inputs["Strength"].default_value = k
            lights.append({"prim": str(prim.GetPath()), "kind": "dome", "color": c, "strength": k})
    scene.world = world
    # USD world -> Blender world, from a mesh (the importer's axis and unit conversion).
    ref = next(((ob, prims[ob.name]) for ob in mesh_obs if prims[ob.name] is not None), None)
    to_blender = None
    if ref is not None:
        usd_l2w = np.array(UsdGeom.Xformable(ref[1]).ComputeLocalToWorldTransform(tc), dtype=np.float64).T
        to_blender = np.array(ref[0].matrix_world, dtype=np.float64) @ np.linalg.inv(usd_l2w)
    suns = []
    for ob in scene.objects:
        if ob.type != "LIGHT":
            continue
        prim = next((p for p in stage.Traverse() if p.GetName() == ob.name.split(".")[0]
                     and (p.IsA(UsdLux.DistantLight) or p.HasAPI(UsdLux.LightAPI))), None)
        entry = {"object": ob.name, "type": ob.data.type, "imported_energy": float(ob.data.energy),
                 "imported_color": list(ob.data.color)}
        if ob.data.type == "SUN" and prim is not None and prim.IsA(UsdLux.DistantLight):
            c, k, angle = _light_of(prim, tc)
            entry.update({"prim": str(prim.GetPath()), "kind": "distant", "imported_angle_deg": math.degrees(ob.data.angle),
                          "usd_intensity_x_exposure": k, "usd_color": c, "usd_angle_deg": angle})
            entry["imported_normalize"] = bool(getattr(ob.data, "normalize", True))
            # Strength = irradiance at normal incidence only when normalized: the importer carries USD's
            # ``normalize = false``, with which Cycles takes the strength as the disc's radiance.
            if hasattr(ob.data, "normalize"):
                ob.data.normalize = True
            ob.data.energy = k
            ob.data.color = c
            ob.data.angle = math.radians(angle)  # hairgi: the cone's full angle
            entry.update({"strength": k, "angle_deg": angle})
            # The sun's direction in Blender against USD's (-Z of the light), through the import's transform.
            d_bl = -np.array(ob.matrix_world, dtype=np.float64)[:3, 2]
            d_bl /= np.linalg.norm(d_bl)
            if to_blender is not None:
                l2w = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(tc), dtype=np.float64).T
                d_usd = to_blender[:3, :3] @ (-l2w[:3, 2])
                d_usd /= np.linalg.norm(d_usd)
                entry["direction_error_deg"] = math.degrees(math.acos(max(-1.0, min(1.0, float(d_bl @ d_usd)))))
            suns.append(ob)
        else:
            entry["note"] = "not a DistantLight: left as imported (its units are not checked)"
        lights.append(entry)

    cy = scene.cycles
    scene.render.engine = "CYCLES"
    cy.device = "CPU"
    cy.use_adaptive_sampling = False
    cy.use_denoising = False
    cy.seed = args.seed
    cy.sample_clamp_direct = 0.0
    cy.sample_clamp_indirect = 0.0
    cy.max_bounces = args.bounces
    cy.diffuse_bounces = args.bounces
    cy.glossy_bounces = 0
    cy.transmission_bounces = 0
    cy.volume_bounces = 0
    cy.transparent_max_bounces = 0
    cy.caustics_reflective = False
    cy.caustics_refractive = False
    scene.cycles_curves.shape = "THICK"  # round 3D curves (POLY curves are round linear segments anyway)
    scene.render.threads_mode = "FIXED" if args.threads else "AUTO"
    if args.threads:
        scene.render.threads = args.threads
    seconds = {"truth": truth_meta.get("seconds") if isinstance(truth_meta, dict) else None,
               "import_and_setup": time.perf_counter() - t_import}

    # The bakes.
    # The indirect bake in two halves of independent seeds: their mean is the estimate, their
    # difference its noise (the corners of a vertex share a seed, so cannot tell it).
    t = time.perf_counter()
    half = max(1, args.samples // 2)
    bakes = {"indirect_a": _bake_corners(mesh_obs, "cy_indirect_a", {"INDIRECT"}, half, args.seed),
             "indirect_b": _bake_corners(mesh_obs, "cy_indirect_b", {"INDIRECT"}, half, args.seed + 7919)}
    seconds["bake_indirect"] = time.perf_counter() - t
    if args.direct_samples > 0:
        strength = bg.inputs["Strength"].default_value
        energies = [s.data.energy for s in suns]
        cy.max_bounces = 0
        bg.inputs["Strength"].default_value = 0.0
        t = time.perf_counter()
        bakes["direct_sun"] = _bake_corners(mesh_obs, "cy_sun", {"DIRECT"}, args.direct_samples, args.seed)
        bg.inputs["Strength"].default_value = strength
        for s in suns:
            s.data.energy = 0.0
        bakes["direct_dome"] = _bake_corners(mesh_obs, "cy_dome", {"DIRECT"}, args.direct_samples, args.seed)
        for s, e in zip(suns, energies):
            s.data.energy = e
        cy.max_bounces = args.bounces
        seconds["bake_direct"] = time.perf_counter() - t

    # Per mesh prim: Cycles, hairgi and the truth at every USD point.
    results = []
    per_vertex = {}
    for ob in mesh_obs:
        prim = prims[ob.name]
        if prim is None:
            continue
        path = str(prim.GetPath())
        mesh = UsdGeom.Mesh(prim)
        usd_pts = np.asarray(mesh.GetPointsAttr().Get(tc), dtype=np.float64)
        n = len(usd_pts)
        vmap, offset, how = _vertex_map(ob, usd_pts, shifts.get(ob.name, np.zeros(3)))
        cyc = {}
        for name, per_loop in bakes.items():
            loops, vi = per_loop[ob.name]
            v, corners = _per_vertex(loops, vi, len(ob.data.vertices))
            cyc[name] = _to_usd(v, vmap, n)
        cyc["indirect"] = 0.5 * (cyc["indirect_a"] + cyc["indirect_b"])
        api = UsdGeom.PrimvarsAPI(prim)
        ours = api.GetPrimvar("indirect")
        ours = np.asarray(ours.Get(tc), dtype=np.float64).reshape(-1, 3) if ours and ours.HasValue() else None
        env = api.GetPrimvar("hairgi:environment")
        env = np.asarray(env.Get(tc), dtype=np.float64).reshape(-1, 3) if env and env.HasValue() else None
        tr = (truth or {}).get(path)
        g = lambda a: None if a is None else a.mean(axis=1)  # noqa: E731
        c_ind = cyc["indirect"]
        c_se = 0.5 * np.abs(cyc["indirect_a"].mean(axis=1) - cyc["indirect_b"].mean(axis=1))  # per vertex, rough
        row = {"prim": path, "object": ob.name, "vertices": n, "vertex_map": how, "map_max_offset": offset,
               "corners_per_vertex": float(corners.mean()), "albedo": list(albedo[ob.name]),
               "cycles": {"mean": float(np.nanmean(g(c_ind))), "rgb": np.nanmean(c_ind, axis=0).tolist(),
                          "noise_rms": float(np.sqrt(np.nanmean(c_se ** 2)))}}
        if ours is not None and len(ours) == n:
            row["hairgi"] = {"mean": float(g(ours).mean()), "rgb": ours.mean(axis=0).tolist()}
            row["hairgi_vs_cycles"] = compare(g(ours), g(c_ind))
        if tr is not None:
            t_ind = tr["indirect"]
            row["truth"] = {"mean": float(np.nanmean(g(t_ind))), "rgb": np.nanmean(t_ind, axis=0).tolist(),
                            "noise_rms": float(np.sqrt(np.nanmean(tr["indirect_se"] ** 2)))}
            row["truth_vs_cycles"] = compare(g(t_ind), g(c_ind))
            if ours is not None and len(ours) == n:
                row["hairgi_vs_truth"] = compare(g(ours), g(t_ind))
        cols = {"cycles": g(c_ind)}
        if ours is not None and len(ours) == n:
            cols["hairgi"] = g(ours)
        if tr is not None:
            cols["truth"] = g(tr["indirect"])
        row["deciles_by_cycles"] = deciles(g(c_ind), cols)
        key = path.replace("/", "|")
        per_vertex[f"{key}::cycles_indirect"] = c_ind
        per_vertex[f"{key}::cycles_indirect_se"] = c_se
        per_vertex[f"{key}::cycles_indirect_a"] = cyc["indirect_a"]
        per_vertex[f"{key}::cycles_indirect_b"] = cyc["indirect_b"]
        for name in ("direct_sun", "direct_dome"):
            if name in cyc:
                per_vertex[f"{key}::cycles_{name}"] = cyc[name]
        if ours is not None:
            per_vertex[f"{key}::hairgi_indirect"] = ours
        if env is not None:
            per_vertex[f"{key}::hairgi_environment"] = env
        for name, a in (tr or {}).items():
            per_vertex[f"{key}::truth_{name}"] = a
        if "direct_sun" in cyc:
            sun_c = cyc["direct_sun"]
            dome_c = cyc["direct_dome"]
            d = {"cycles_sun_mean": float(np.nanmean(g(sun_c))), "cycles_dome_mean": float(np.nanmean(g(dome_c)))}
            if tr is not None and truth_meta:
                kinds = [l["kind"] for l in truth_meta["lights"]]
                sun_t = sum((tr[f"direct{i}"] for i, k in enumerate(kinds) if k == "distant"), np.zeros((n, 3)))
                dome_t = sum((tr[f"direct{i}"] for i, k in enumerate(kinds) if k == "dome"), np.zeros((n, 3)))
                d["sun_cycles_vs_truth"] = compare(g(sun_c), g(sun_t))
                d["dome_cycles_vs_truth"] = compare(g(dome_c), g(dome_t))
                # Unoccluded, well lit vertices: the ratio is the units' (and nothing else's).
                lit = g(sun_t) > 0.25 * np.nanmax(g(sun_t))
                if lit.any():
                    ratio = g(sun_c)[lit] / g(sun_t)[lit]
                    d["sun_ratio_lit"] = {"n": int(lit.sum()), "median": float(np.nanmedian(ratio)),
                                          "p05": float(np.nanpercentile(ratio, 5)), "p95": float(np.nanpercentile(ratio, 95))}
            if env is not None and len(env) == n:
                d["dome_cycles_vs_hairgi_environment"] = compare(g(dome_c), g(env))
            row["direct"] = d
        results.append(row)

    summary = {"format": FORMAT, "layer": layer, "frame": frame, "blender": bpy.app.version_string,
               "samples": args.samples, "direct_samples": args.direct_samples, "bounces": args.bounces, "seed": args.seed,
               "threads": args.threads, "scene_shift": centre, "hair": hair_info, "lights": lights,
               "truth": truth_meta if isinstance(truth_meta, dict) else {"error": truth_meta},
               "meshes": results}
    seconds["total"] = time.perf_counter() - t_start
    summary["seconds"] = seconds
    summary = _round(summary)
    print(format_table(summary))
    if args.arrays:
        path = os.path.abspath(args.arrays)
        tmp = f"{path}.tmp-{os.getpid()}.npz"
        np.savez(tmp, **per_vertex)
        os.replace(tmp, path)
    if args.json:
        path = os.path.abspath(args.json)
        tmp = f"{path}.tmp-{os.getpid()}"
        with open(tmp, "w") as f:
            json.dump(summary, f, indent=1)
        os.replace(tmp, path)
    return summary


def format_table(s):
    lines = [f"cycles_bake_indirect: {os.path.basename(s['layer'])} frame {s['frame']:g}, Blender {s['blender']}, "
             f"{s['samples']} samples per corner; seconds {s['seconds']}"]
    lines.append("indirect (mean of R, G, B), per mesh: means Cycles / hairgi / truth; A vs B: MAE, MAE / mean B, "
                 "bias / mean B, r")
    for r in s["meshes"]:
        c = r["cycles"]
        h = r.get("hairgi", {}).get("mean")
        t = r.get("truth", {}).get("mean")
        lines.append(f"  {r['prim']}: {c['mean']:.4f} / {h if h is None else f'{h:.4f}'} / "
                     f"{t if t is None else f'{t:.4f}'} (Cycles noise {c['noise_rms']:.4f}"
                     + (f", truth {r['truth']['noise_rms']:.4f})" if t is not None else ")"))
        for key in ("hairgi_vs_cycles", "truth_vs_cycles", "hairgi_vs_truth"):
            st = r.get(key)
            if st and st.get("n"):
                rel = "n/a" if st["rel_mae"] is None else f"{100 * st['rel_mae']:5.1f} %"
                rb = "n/a" if st["rel_bias"] is None else f"{100 * st['rel_bias']:+5.1f} %"
                r_ = "n/a" if st["r"] is None else f"{st['r']:.3f}"
                lines.append(f"    {key:16s} MAE {st['mae']:.4f}  rel {rel}  bias {st['bias']:+.4f} ({rb})  r {r_}")
        d = r.get("direct")
        if d:
            parts = [f"Cycles sun {d['cycles_sun_mean']:.4f}, dome {d['cycles_dome_mean']:.4f}"]
            for key in ("sun_cycles_vs_truth", "dome_cycles_vs_truth", "dome_cycles_vs_hairgi_environment"):
                st = d.get(key)
                if st and st.get("n"):
                    rb = "n/a" if st["rel_bias"] is None else f"{100 * st['rel_bias']:+.1f} %"
                    parts.append(f"{key} mean {st['mean_a']:.4f}/{st['mean_b']:.4f} bias {rb}")
            if d.get("sun_ratio_lit"):
                q = d["sun_ratio_lit"]
                parts.append(f"sun ratio (lit) median {q['median']:.4f} [{q['p05']:.3f}, {q['p95']:.3f}]")
            lines.append("    direct: " + "; ".join(parts))
    return "\n".join(lines)


if __name__ == "__main__":
    main()
