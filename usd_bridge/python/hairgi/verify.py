"""``hairgi verify``: hairgi's baked AO against ray-traced ground truth (Embree).

For N random points of each ``/HairGI/...`` Points prim and N random vertices of
each mesh with ``primvars:ao`` in the output, at every frame (time sample) of
the output, the AO is recomputed with K cosine-distributed rays against every
hair curve and every mesh of the input, at the same positions and about the
same normals as ours. The truth's backend (``--truth``): ``native``, Embree's
round curves of each prim's basis (:mod:`hairgi.native_curves`, needs a C
compiler and the embreex wheel's Embree 4, else Debian's libembree-dev); ``tubes``, triangulated tubes of the
curves' width through embreex (:mod:`hairgi.groundtruth`); ``auto`` (the
default), native where it can be built and loaded, else tubes. Per prim and frame: mean absolute error, RMS, 95th percentile of
|error|, bias (mean of ours − truth) and the ray-noise floor (RMS of the
per-point standard errors). Between consecutive frames, for the same points
(same ``curveIndex`` and ``u``; same vertex index): mean |Δao| of ours and of
the truth (flicker ratio = ours / truth). A point's rays depend only on (seed,
its identity, ray index), so the truth's Δ between frames is not inflated by
independent ray noise.

Ray origins: the point moved along its normal by ``bias`` (default 1e-5 of the
scene's bounding-box diagonal). A hair point lies on its strand's axis; its own
strand within ``OWN_STRAND_WINDOW_WIDTHS`` hair widths of arc length is not an
occluder (the point stands for the strand's surface), farther along it is.
See ``docs/verify.md``.

Where the output has ``indirect`` (the scene has lights), the same points are
scored against a ray-traced one bounce (:mod:`hairgi.bounce`: the same rays,
each hit lit by the bake's lights with shadow rays), on the mean of R, G, B,
with the relative MAE and bias. With ``--cvs N``, N random CVs per hair prim
of every curve (baked or not) score the per-CV ``ao`` / ``indirect`` a hair
shader reads, at the CV, about the nearest cloud point's normal.

    hairgi verify INPUT OUTPUT [--samples N] [--rays K] [--seed S] [--truth auto|native|tubes] [--cvs N]
                  [--no-indirect] [--light-samples S] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time as _time

import numpy as np
from pxr import Sdf, Usd, UsdGeom

from . import bounce
from . import groundtruth as gt
from . import native_curves as nc

FORMAT = "hairgi.verify/1"
DEFAULT_SAMPLES = 256
DEFAULT_RAYS = 256
TRUTHS = ("auto", "native", "tubes")


def resolve_truth(truth="auto"):
    """``(backend, fallback)``: the backend ``truth`` runs on, ``"native"`` or
    ``"tubes"``, and for ``auto`` falling back to tubes, the one-line reason
    (else None). Raises ImportError (saying why) when the backend asked for, or
    for ``auto`` neither, can run."""
    if truth not in TRUTHS:
        raise ValueError(f"truth {truth!r}: expected one of {', '.join(TRUTHS)}")
    if truth == "tubes":
        gt._embree()
        return "tubes", None
    try:
        nc.load()
        return "native", None
    except nc.NativeUnavailable as exc:
        if truth == "native":
            raise ImportError(f"native round-curve truth unavailable: {exc}") from None
        reason = str(exc)
    try:
        gt._embree()
    except ImportError as exc:
        raise ImportError(f"no ground truth can run: native round curves unavailable ({reason}); {exc}") from None
    return "tubes", reason


def _embree_version(backend):
    if backend == "native":
        return f"Embree {nc.load().embree_version}"
    from importlib import metadata

    try:
        return f"embreex {metadata.version('embreex')}"
    except metadata.PackageNotFoundError:
        return "embreex"


def _scene(backend, stage, tc):
    if backend == "native":
        return nc.NativeCurvesScene(stage, tc)
    return gt.GroundTruthScene(stage, tc)


def fallback_line(prog, section):
    """The line saying why ``auto`` fell back to tubes, or None."""
    t = section.get("truth") or {}
    if t.get("fallback"):
        return f"{prog}: truth: tubes (embreex), the native round curves being unavailable: {t['fallback']}"
    return None


def _times(attrs):
    """Sorted time codes authored on any of ``attrs``; [Default] when none."""
    ts = set()
    for a in attrs:
        if a:
            ts.update(a.GetTimeSamples())
    return [Usd.TimeCode(t) for t in sorted(ts)] or [Usd.TimeCode.Default()]


def _time_value(tc):
    return None if tc.IsDefault() else float(tc.GetValue())


def _stats(ours, truth, stderr):
    err = ours - truth
    a = np.abs(err)
    return {
        "n": int(len(err)),
        "mae": float(a.mean()),
        "rms": float(np.sqrt(np.mean(err * err))),
        "p95": float(np.percentile(a, 95)),
        "bias": float(err.mean()),
        "noise_rms": float(np.sqrt(np.mean(stderr * stderr))),
        "ours_mean": float(ours.mean()),
        "truth_mean": float(truth.mean()),
    }


def _grey(rgb):
    """The scalar an ``indirect`` is scored by: the mean of its three channels."""
    return np.asarray(rgb, dtype=np.float64).reshape(-1, 3).mean(axis=1)


def _indirect_stats(ours_rgb, truth_rgb, grey_se):
    """:func:`_stats` of the channel means of ``indirect`` (ours, truth (N, 3);
    the truth's standard error of the channel mean (N,)), with the relative
    MAE and bias (÷ the truth's mean; null when it is 0) and the mean per
    channel of each."""
    st = _stats(_grey(ours_rgb), _grey(truth_rgb), grey_se)
    tm = st["truth_mean"]
    st["rel_mae"] = st["mae"] / tm if tm > 0 else None
    st["rel_bias"] = st["bias"] / tm if tm > 0 else None
    st["ours_rgb"] = [float(x) for x in np.asarray(ours_rgb).reshape(-1, 3).mean(axis=0)]
    st["truth_rgb"] = [float(x) for x in np.asarray(truth_rgb).reshape(-1, 3).mean(axis=0)]
    return st


def _hash_text(text):
    h = 1469598103934665603
    for ch in text.encode():
        h = ((h ^ ch) * 1099511628211) & 0xFFFFFFFFFFFFFFFF
    return h


def hair_targets(output_stage):
    """``(points prim, source hair path)`` for each Points prim under /HairGI with ao."""
    root = output_stage.GetPrimAtPath("/HairGI")
    out = []
    if not root:
        return out
    for prim in Usd.PrimRange(root):
        if not prim.IsA(UsdGeom.Points):
            continue
        if not UsdGeom.PrimvarsAPI(prim).GetPrimvar("ao"):
            continue
        src = prim.GetCustomDataByKey("hairgi:source")
        if not src:
            src = "/" + str(prim.GetPath().MakeRelativePath("/HairGI"))
        out.append((prim, str(src)))
    return out


def mesh_targets(output_stage):
    out = []
    for prim in output_stage.Traverse():
        if prim.IsA(UsdGeom.Mesh):
            pv = UsdGeom.PrimvarsAPI(prim).GetPrimvar("ao")
            if pv and pv.HasAuthoredValue():
                out.append(prim)
    return out


def _read_hair_frame(prim, tc):
    pts = UsdGeom.Points(prim)
    api = UsdGeom.PrimvarsAPI(prim)
    p = np.asarray(pts.GetPointsAttr().Get(tc) or [], dtype=np.float64).reshape(-1, 3)
    n = np.asarray(pts.GetNormalsAttr().Get(tc) or [], dtype=np.float64).reshape(-1, 3)
    ao = np.asarray(api.GetPrimvar("ao").Get(tc) or [], dtype=np.float64)
    ci = np.asarray(api.GetPrimvar("hairgi:curveIndex").Get(tc) or [], dtype=np.int64)
    u = np.asarray(api.GetPrimvar("hairgi:u").Get(tc) or [], dtype=np.float32)
    m = len(p)
    if not (len(n) == len(ao) == len(ci) == len(u) == m):
        raise ValueError(f"{prim.GetPath()} at {_time_value(tc)}: points {m}, normals {len(n)}, ao {len(ao)}, "
                         f"curveIndex {len(ci)}, u {len(u)}: sizes differ")
    return p, n, ao, ci, u


def _pick(keys_by_frame, n_samples, rng):
    """Per frame, indices of up to ``n_samples`` rows: the same identities
    where they persist (chosen on the first frame), topped up at random."""
    chosen = None
    picks = []
    for keys in keys_by_frame:
        n = len(keys)
        pos = {k: i for i, k in enumerate(keys)}
        if chosen is None:
            idx = rng.permutation(n)[:n_samples]
            chosen = [keys[i] for i in idx]
        idx = [pos[k] for k in chosen if k in pos]
        if len(idx) < min(n_samples, n):
            taken = set(idx)
            rest = [i for i in rng.permutation(n) if i not in taken]
            idx += rest[:min(n_samples, n) - len(idx)]
            chosen = [keys[i] for i in idx]
        picks.append(np.asarray(sorted(idx), dtype=np.int64))
    return picks


def _temporal(frames, keyed):
    """Mean |Δao| of ours and truth between consecutive frames over shared identities."""
    out = []
    for (t0, d0), (t1, d1) in zip(list(zip(frames, keyed))[:-1], list(zip(frames, keyed))[1:]):
        shared = sorted(set(d0) & set(d1))
        if not shared:
            out.append({"from": t0, "to": t1, "n": 0})
            continue
        o = np.array([[d0[k][0], d1[k][0]] for k in shared])
        t = np.array([[d0[k][1], d1[k][1]] for k in shared])
        e = np.array([[d0[k][2], d1[k][2]] for k in shared])
        do, dt = np.abs(o[:, 1] - o[:, 0]).mean(), np.abs(t[:, 1] - t[:, 0]).mean()
        # What |Δ| of the truth would be from ray noise alone, were the two
        # frames' rays independent (they are not: same rays relative to the
        # strand / mesh, so this is an upper bound of the noise part).
        noise = float(np.mean(np.sqrt(2 / np.pi) * np.sqrt(e[:, 0] ** 2 + e[:, 1] ** 2)))
        out.append({"from": t0, "to": t1, "n": len(shared), "ours_mean_abs_delta": float(do),
                    "truth_mean_abs_delta": float(dt), "truth_delta_noise_bound": noise,
                    "flicker_ratio": float(do / dt) if dt > 0 else (None if do > 0 else 1.0)})
    return out


def _bake_params(output_stage, hair):
    """The bake's parameters (the JSON the Points prims carry as
    ``hairgi:params``), or {} when none is readable."""
    for prim, _ in hair:
        text = prim.GetCustomDataByKey("hairgi:params")
        if text:
            try:
                return json.loads(text)
            except (TypeError, ValueError):
                continue
    return {}


def _primvar_array(prim, name, tc, tail=()):
    """A primvar of ``prim`` at ``tc`` as a float64 array, or None when it has no value."""
    if not prim:
        return None
    pv = UsdGeom.PrimvarsAPI(prim).GetPrimvar(name)
    if not pv or not pv.HasAuthoredValue():
        return None
    v = pv.Get(tc)
    if v is None:
        return None
    return np.asarray(v, dtype=np.float64).reshape((-1,) + tuple(tail))


def _nearest_rows(points, queries, chunk=256):
    """Index of the nearest of ``points`` (M, 3) to each of ``queries`` (N, 3), brute force."""
    out = np.zeros(len(queries), dtype=np.int64)
    for a in range(0, len(queries), chunk):
        q = queries[a:a + chunk]
        d2 = ((q[:, None, :] - points[None, :, :]) ** 2).sum(-1)
        out[a:a + chunk] = d2.argmin(axis=1)
    return out


def _curve_u_of_cvs(h, curve, cvs, n_u=257):
    """Curve parameter of the point of curve ``curve`` nearest each of ``cvs`` (dense sampling)."""
    u = np.linspace(0.0, 1.0, n_u)
    pos, _ = gt.evaluate_curve(h.ctype, h.basis, h.wrap, h.cvs_world[curve], u)
    return u[((cvs[:, None, :] - pos[None, :, :]) ** 2).sum(-1).argmin(axis=1)]


def _pool(rows, extra=()):
    """Rows of per-frame statistics pooled, weighted by ``n``."""
    rows = [f for f in rows if f and f.get("n", 0) > 0]
    if not rows:
        return None
    w = np.array([f["n"] for f in rows], dtype=np.float64)
    out = {
        "n": int(w.sum()),
        "mae": float(np.average([f["mae"] for f in rows], weights=w)),
        "rms": float(np.sqrt(np.average([f["rms"] ** 2 for f in rows], weights=w))),
        "p95_max": float(max(f["p95"] for f in rows)),
        "bias": float(np.average([f["bias"] for f in rows], weights=w)),
        "noise_rms": float(np.sqrt(np.average([f["noise_rms"] ** 2 for f in rows], weights=w))),
    }
    if "rel_mae" in extra:
        tm = float(np.average([f["truth_mean"] for f in rows], weights=w))
        out["truth_mean"] = tm
        out["ours_mean"] = float(np.average([f["ours_mean"] for f in rows], weights=w))
        out["rel_mae"] = out["mae"] / tm if tm > 0 else None
        out["rel_bias"] = out["bias"] / tm if tm > 0 else None
    return out


def _pool_temporal(temps):
    temps = [t for t in temps if t.get("n", 0) > 0]
    if not temps:
        return {}
    tw = np.array([t["n"] for t in temps], dtype=np.float64)
    do = float(np.average([t["ours_mean_abs_delta"] for t in temps], weights=tw))
    dt = float(np.average([t["truth_mean_abs_delta"] for t in temps], weights=tw))
    return {"ours_mean_abs_delta": do, "truth_mean_abs_delta": dt, "flicker_ratio": do / dt if dt > 0 else None}


def verify(input_stage, output_stage, samples=DEFAULT_SAMPLES, rays=DEFAULT_RAYS, seed=0, bias=None,
           max_distance=None, progress=None, truth="auto", per_point=None, indirect=True, cvs=0,
           light_samples=1, per_point_extra=None, curve_points=0):
    """Compares the output's AO (and ``indirect``) with Embree ground truth. Returns a JSON-able dict.

    ``input_stage``: the scene that was baked; ``output_stage``: the baked layer
    opened as a stage (it sublayers the input, so its meshes compose). ``bias``
    default: 1e-5 of the scene diagonal per frame. ``max_distance``: occluders
    beyond are ignored (use the bake's ``gi.max_distance`` if it set one).
    ``truth``: ``"auto"``, ``"native"`` or ``"tubes"`` (:func:`resolve_truth`).
    ``per_point``: a dict that, when given, receives per (prim, time) the
    sampled rows and their ours, truth and standard error arrays (AO).
    ``per_point_extra``: the same for ``indirect`` (keys (prim, time,
    "indirect"): rows, ours (N, 3), truth (N, 3), standard error of the
    channel mean) and the CVs (keys (hair prim, time, "cvs") and (…,
    "cvs_indirect"): (curve, CV) pairs, ours, truth, standard error, baked;
    along the curves (…, "curve_points") the same with (curve, sample)
    pairs and the samples' curve parameters after them).
    ``indirect``: also score ``indirect`` against the ray-traced one bounce
    (:mod:`hairgi.bounce`, ``light_samples`` shadow rays per light and hit)
    where the output has it. ``cvs``: also score the per-CV ``ao`` /
    ``indirect`` of ``cvs`` random CVs per hair prim and frame, of every
    curve, baked or not (the result's ``cvs``). ``curve_points``: also
    score ``curve_points`` random points along the curves per hair prim and
    frame with what a renderer reads there, the per-CV values interpolated
    with the curve's basis (the result's ``curve_points``).
    """
    t_start = _time.perf_counter()
    backend, fallback = resolve_truth(truth)
    n_traced = 0
    n_ind_traced = 0
    rng = np.random.default_rng(seed)
    hair = hair_targets(output_stage)
    meshes = mesh_targets(output_stage)
    attrs = [UsdGeom.Points(p).GetPointsAttr() for p, _ in hair]
    attrs += [UsdGeom.PrimvarsAPI(m).GetPrimvar("ao").GetAttr() for m in meshes]
    frames = _times(attrs)
    params = _bake_params(output_stage, hair)
    bounces = int((params.get("gi") or {}).get("bounces", 1) or 1)
    ind_info = {"enabled": bool(indirect), "bounces": 1, "bake_bounces": bounces,
                "light_samples": int(light_samples), "lights": [], "error": None}
    if indirect and bounces != 1:
        ind_info["error"] = f"the bake used {bounces} bounces; the indirect truth traces one"
    # Rows to sample, chosen up front so that identities persist over frames.
    hair_rows = {}
    for prim, src in hair:
        data = [_read_hair_frame(prim, tc) for tc in frames]
        keys = [list(zip(d[3].tolist(), d[4].view(np.uint32).tolist())) for d in data]
        hair_rows[str(prim.GetPath())] = (data, _pick(keys, samples, rng), keys)
    mesh_rows = {}
    for m in meshes:
        pv = UsdGeom.PrimvarsAPI(m).GetPrimvar("ao")
        n_v = max((len(pv.Get(tc) or []) for tc in frames), default=0)
        mesh_rows[str(m.GetPath())] = np.sort(rng.permutation(n_v)[:samples])
    # The per-CV modes: at the CVs, and along the curves as a renderer reads them.
    cv_modes = [(name, n, along, np.random.default_rng([seed, salt]), {}) for name, n, along, salt in
                (("cvs", cvs, False, 0xC5), ("curve_points", curve_points, True, 0xC6)) if n]
    results = {str(p.GetPath()): {"prim": str(p.GetPath()), "kind": "hair", "source": src, "frames": []} for p, src in hair}
    results.update({str(m.GetPath()): {"prim": str(m.GetPath()), "kind": "mesh", "frames": []} for m in meshes})
    keyed = {k: [] for k in results}
    keyed_ind = {k: [] for k in results}
    cv_results = {m[0]: {src: {"prim": src, "frames": []} for _, src in hair} for m in cv_modes}
    cv_keyed = {m[0]: {src: ([], []) for _, src in hair} for m in cv_modes}
    scene_info = []

    def _ind(scene, lights, pts, nrm, b, sid, ex=None, tan=None):
        return bounce.indirect(scene, lights, pts, nrm, rays, seed=seed, bias=b, max_distance=max_distance,
                               stream_ids=sid, exclude=ex, reference=tan, light_samples=light_samples, grey=True)

    def _score_indirect(scene, lights, b, prim, path, tc, n_rows, idx, pts, nrm, sid, ex, ref, key_of, st):
        """``prim``'s ``indirect`` at rows ``idx`` (of ``n_rows``) against the
        one-bounce truth into ``st["indirect"]``; returns the values keyed by
        ``key_of(row)`` for the flicker and the rays traced."""
        ours_ind = _primvar_array(prim, "indirect", tc, (3,)) if lights is not None else None
        if ours_ind is None or len(ours_ind) != n_rows or not len(idx):
            return {}, 0
        ti, _, tse = _ind(scene, lights, pts, nrm, b, sid, ex, ref)
        good = np.isfinite(ti).all(axis=1) & np.isfinite(ours_ind[idx]).all(axis=1)
        kd = {}
        if good.any():
            st["indirect"] = _indirect_stats(ours_ind[idx][good], ti[good], tse[good])
            kd = {key_of(i): (float(o), float(tv), float(e)) for i, o, tv, e, g in
                  zip(idx, _grey(ours_ind[idx]), _grey(ti), tse, good) if g}
        if per_point_extra is not None:
            per_point_extra[(path, _time_value(tc), "indirect")] = (idx, ours_ind[idx], ti, tse)
        return kd, len(idx) * rays

    for fi, tc in enumerate(frames):
        t0 = _time.perf_counter()
        scene = _scene(backend, input_stage, tc)
        t_build = _time.perf_counter() - t0
        b = scene.default_bias if bias is None else float(bias)
        lights = None
        if indirect and ind_info["error"] is None:
            try:
                lights = bounce.read_lights(input_stage, tc)
                if fi == 0:
                    ind_info["lights"] = [f"{l['kind']} {l.get('name', '')}".strip() for l in lights]
            except bounce.Unsupported as exc:
                ind_info["error"] = str(exc)
        t0 = _time.perf_counter()
        for prim, src in hair:
            path = str(prim.GetPath())
            data, picks, keys = hair_rows[path]
            p, n, ao, ci, u = data[fi]
            idx = picks[fi]
            if src not in scene.hair:
                results[path]["frames"].append({"time": _time_value(tc), "n": 0,
                                                "error": f"{src} is not a visible, readable BasisCurves prim of the input"})
                keyed[path].append({})
                keyed_ind[path].append({})
                for name, *_ in cv_modes:
                    cv_results[name][src]["frames"].append({"time": _time_value(tc), "n": 0, "error": f"{src}: not in the input"})
                    cv_keyed[name][src][0].append({})
                    cv_keyed[name][src][1].append({})
                continue
            ph = _hash_text(src)
            sid = np.array([int(gt.stream_id(ph, int(c), int(uu))) for c, uu in
                            zip(ci[idx], u[idx].view(np.uint32))], dtype=np.uint64)
            ex = scene.own_strand(src, ci[idx], u[idx].astype(np.float64))
            tan = scene.strand_tangent(src, ci[idx], u[idx].astype(np.float64))
            truth, se = scene.ambient_occlusion(p[idx], n[idx], rays, seed=seed, bias=b, max_distance=max_distance,
                                                stream_ids=sid, exclude=ex, reference=tan)
            n_traced += len(idx) * rays
            if per_point is not None:
                per_point[(path, _time_value(tc))] = (idx, ao[idx], truth, se)
            ok = np.isfinite(truth) & np.isfinite(ao[idx])
            st = _stats(ao[idx][ok], truth[ok], se[ok]) if ok.any() else {"n": 0}
            st["time"] = _time_value(tc)
            st["n_points"] = int(len(p))
            kd, traced = _score_indirect(scene, lights, b, prim, path, tc, len(p), idx, p[idx], n[idx], sid, ex, tan,
                                         lambda i: keys[fi][i], st)
            n_ind_traced += traced
            results[path]["frames"].append(st)
            keyed[path].append({keys[fi][i]: (float(ao[i]), float(tv), float(e)) for i, tv, e, good in zip(idx, truth, se, ok) if good})
            keyed_ind[path].append(kd)
            for name, n_cv, along, cv_rng, cv_rows in cv_modes:
                n_cv_ao, n_cv_ind = _verify_cvs(scene, output_stage, src, tc, cv_rows, n_cv, cv_rng, p, n, ci, lights, b,
                                                rays, seed, max_distance, _ind, cv_results[name][src],
                                                cv_keyed[name][src], per_point_extra, along=along)
                n_traced += n_cv_ao
                n_ind_traced += n_cv_ind
        for m in meshes:
            path = str(m.GetPath())
            ours = np.asarray(UsdGeom.PrimvarsAPI(m).GetPrimvar("ao").Get(tc) or [], dtype=np.float64)
            if path not in scene.meshes:
                results[path]["frames"].append({"time": _time_value(tc), "n": 0,
                                                "error": f"{path} is not a visible Mesh of the input"})
                keyed[path].append({})
                keyed_ind[path].append({})
                continue
            pw, tris, nrm, _ = scene.meshes[path]
            idx = mesh_rows[path]
            idx = idx[(idx < len(ours)) & (idx < len(pw))]
            idx = idx[np.linalg.norm(nrm[idx], axis=1) > 0] if len(idx) else idx
            sid = np.array([int(gt.stream_id(_hash_text(path), int(i))) for i in idx], dtype=np.uint64)
            edge = gt.vertex_edge(pw, tris)[idx]
            truth, se = scene.ambient_occlusion(pw[idx], nrm[idx], rays, seed=seed, bias=b,
                                                max_distance=max_distance, stream_ids=sid, reference=edge)
            n_traced += len(idx) * rays
            if per_point is not None:
                per_point[(path, _time_value(tc))] = (idx, ours[idx], truth, se)
            ok = np.isfinite(truth) & np.isfinite(ours[idx])
            st = _stats(ours[idx][ok], truth[ok], se[ok]) if ok.any() else {"n": 0}
            st["time"] = _time_value(tc)
            st["n_points"] = int(len(ours))
            kd, traced = _score_indirect(scene, lights, b, m, path, tc, len(ours), idx, pw[idx], nrm[idx], sid, None, edge,
                                         int, st)
            n_ind_traced += traced
            results[path]["frames"].append(st)
            keyed[path].append({int(i): (float(ours[i]), float(tv), float(e)) for i, tv, e, good in zip(idx, truth, se, ok) if good})
            keyed_ind[path].append(kd)
        info = {"time": _time_value(tc), "triangles": int(scene.n_triangles), "bias": b,
                "build_seconds": t_build, "trace_seconds": _time.perf_counter() - t0}
        if backend == "native":
            info.update({"segments": int(scene.n_segments), "bvh_seconds": scene.build_seconds})
            scene.close()
        scene_info.append(info)
        if progress:
            progress(fi + 1, len(frames))
    tvals = [_time_value(tc) for tc in frames]
    for k, r in results.items():
        r["temporal"] = _temporal(tvals, keyed[k]) if len(frames) > 1 else []
        if any(keyed_ind[k]):
            r["temporal_indirect"] = _temporal(tvals, keyed_ind[k]) if len(frames) > 1 else []
    prims = list(results.values())
    overall = {}
    for kind in ("hair", "mesh"):
        pooled = _pool([f for r in prims if r["kind"] == kind for f in r["frames"]])
        if pooled:
            overall[kind] = pooled
            overall[kind].update(_pool_temporal([t for r in prims if r["kind"] == kind for t in r["temporal"]]))
            pi = _pool([f.get("indirect") for r in prims if r["kind"] == kind for f in r["frames"]], ("rel_mae",))
            if pi:
                pi.update(_pool_temporal([t for r in prims if r["kind"] == kind for t in r.get("temporal_indirect", [])]))
                overall[kind]["indirect"] = pi
    out = {
        "format": FORMAT,
        "samples": int(samples),
        "rays": int(rays),
        "seed": int(seed),
        "max_distance": max_distance,
        "truth": {"backend": backend, "embree": _embree_version(backend), "fallback": fallback,
                  "rays_traced": int(n_traced), "build_seconds": float(sum(i["build_seconds"] for i in scene_info)),
                  "trace_seconds": float(sum(i["trace_seconds"] for i in scene_info)),
                  "indirect_rays_traced": int(n_ind_traced)},
        "indirect": ind_info,
        "own_strand_window_widths": gt.OWN_STRAND_WINDOW_WIDTHS,
        "frames": tvals,
        "scenes": scene_info,
        "prims": prims,
        "overall": overall,
    }
    for name, n_cv, *_ in cv_modes:
        for src, r in cv_results[name].items():
            ka, ki = cv_keyed[name][src]
            r["temporal"] = _temporal(tvals, ka) if len(frames) > 1 else []
            r["temporal_indirect"] = _temporal(tvals, ki) if len(frames) > 1 and any(ki) else []
        cprims = list(cv_results[name].values())
        cover = {}
        pa = _pool([f.get("ao") for r in cprims for f in r["frames"]])
        if pa:
            pa.update(_pool_temporal([t for r in cprims for t in r["temporal"]]))
            for part in ("baked", "unbaked"):
                pp = _pool([(f.get("ao") or {}).get(part) for r in cprims for f in r["frames"]])
                if pp:
                    pa[part] = {k: pp[k] for k in ("n", "mae", "bias")}
            cover["ao"] = pa
        pi = _pool([f.get("indirect") for r in cprims for f in r["frames"]], ("rel_mae",))
        if pi:
            pi.update(_pool_temporal([t for r in cprims for t in r["temporal_indirect"]]))
            cover["indirect"] = pi
        out[name] = {"samples": int(n_cv), "prims": cprims, "overall": cover}
    out["seconds"] = _time.perf_counter() - t_start
    return out


def _verify_cvs(scene, output_stage, src, tc, cv_rows, n_cvs, rng, cloud_p, cloud_n, cloud_ci, lights, b, rays, seed,
                max_distance, ind, result, keyed, extra, along=False):
    """Per-CV ``ao`` / ``indirect`` of hair prim ``src`` at ``tc`` against the
    truth: ``n_cvs`` CVs of every valid curve (chosen on the first frame,
    kept by (curve, CV) identity), each at its position, about the normal of
    the nearest cloud point of this frame, its own strand passed through near
    the curve point nearest the CV. Appends the frame's statistics to
    ``result["frames"]`` and the per-CV values to ``keyed`` (ao, indirect);
    returns the rays traced (ao, indirect).

    ``along``: instead of CVs, ``n_cvs`` points on the curves (a CV's curve
    drawn as in the CV mode, then a curve parameter uniform in [0, 1], kept
    by sample number), each scored with what a renderer reads there: the
    per-CV values interpolated with the curve's own basis (the ``vertex``
    interpolation of ``UsdGeomBasisCurves``, as the positions are), at the
    curve point itself."""
    h = scene.hair[src][0]
    counts = np.asarray(h.counts, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)])
    fr = {"time": _time_value(tc), "n": 0, "n_cvs": int(counts.sum())}
    curves_prim = output_stage.GetPrimAtPath(src)
    ours_ao = _primvar_array(curves_prim, "ao", tc)
    if ours_ao is None or len(ours_ao) != counts.sum():
        fr["error"] = f"{src}: no per-CV primvars:ao of its {int(counts.sum())} CVs in the output"
        result["frames"].append(fr)
        keyed[0].append({})
        keyed[1].append({})
        return 0, 0
    if src not in cv_rows:
        flat = np.sort(rng.permutation(int(counts.sum()))[:n_cvs])
        c = np.searchsorted(starts, flat, side="right") - 1
        # Along the curves: the sample's number and its curve parameter.
        second = np.arange(len(flat)) if along else flat - starts[c]
        cv_rows[src] = (np.column_stack([c, second]), rng.random(len(flat)) if along else None)
    pick, u_pick = cv_rows[src]
    keep = np.array([c < len(counts) and h.cvs_world[c] is not None and (along or j < len(h.cvs_world[c])) for c, j in pick],
                    dtype=bool)
    pick = pick[keep]
    u_pick = u_pick[keep] if along else None
    if not len(pick) or not len(cloud_p):
        fr["error"] = f"{src}: no valid CV sampled" if len(cloud_p) else f"{src}: no cloud points to take normals from"
        result["frames"].append(fr)
        keyed[0].append({})
        keyed[1].append({})
        return 0, 0
    curve = pick[:, 0]
    if along:
        pos = np.empty((len(pick), 3))
        u_of = u_pick
        for c in np.unique(curve):
            sel = curve == c
            pos[sel] = gt.evaluate_curve(h.ctype, h.basis, h.wrap, h.cvs_world[c], u_of[sel])[0]

        def at_samples(values):
            """Per-CV ``values`` (one row a CV) as the curve's basis interpolates them at the samples."""
            v2 = values.reshape(len(values), -1).astype(np.float64)
            out = np.empty((len(pick), v2.shape[1]))
            for c in np.unique(curve):
                sel = curve == c
                out[sel] = gt.evaluate_curve(h.ctype, h.basis, h.wrap, v2[starts[c]:starts[c + 1]], u_of[sel])[0]
            return out.reshape((len(pick),) + values.shape[1:])
    else:
        pos = np.array([h.cvs_world[c][j] for c, j in pick], dtype=np.float64)
        u_of = np.empty(len(pick))
        for c in np.unique(curve):
            sel = curve == c
            u_of[sel] = _curve_u_of_cvs(h, int(c), pos[sel])

        def at_samples(values):
            return values[starts[curve] + pick[:, 1]]
    nearest = _nearest_rows(cloud_p, pos)
    nrm = cloud_n[nearest]
    ph = _hash_text(src)
    salt = 2_000_000 if along else 1_000_000
    sid = np.array([int(gt.stream_id(ph, int(c), salt + int(j))) for c, j in pick], dtype=np.uint64)
    ex = scene.own_strand(src, curve, u_of)
    tan = scene.strand_tangent(src, curve, u_of)
    truth, se = scene.ambient_occlusion(pos, nrm, rays, seed=seed, bias=b, max_distance=max_distance,
                                        stream_ids=sid, exclude=ex, reference=tan)
    traced = len(pick) * rays
    traced_ind = 0
    ours = at_samples(ours_ao)
    ok = np.isfinite(truth) & np.isfinite(ours)
    baked = np.isin(curve, np.unique(cloud_ci))
    fr["n_curves_baked"] = int(len(np.unique(cloud_ci)))
    if ok.any():
        st = _stats(ours[ok], truth[ok], se[ok])
        for part, m in (("baked", baked & ok), ("unbaked", ~baked & ok)):
            if m.any():
                e = ours[m] - truth[m]
                st[part] = {"n": int(m.sum()), "mae": float(np.abs(e).mean()), "rms": float(np.sqrt(np.mean(e * e))),
                            "p95": float(np.percentile(np.abs(e), 95)), "bias": float(e.mean()),
                            "noise_rms": float(np.sqrt(np.mean(se[m] ** 2)))}
        fr["ao"] = st
        fr["n"] = st["n"]
    keyed[0].append({(int(c), int(j)): (float(o), float(t), float(e)) for (c, j), o, t, e, g in zip(pick, ours, truth, se, ok) if g})
    if extra is not None:
        # Along the curves, the samples' curve parameters after the CV mode's five.
        extra[(src, _time_value(tc), "curve_points" if along else "cvs")] = (pick, ours, truth, se, baked) + ((u_of,) if along else ())
    kd = {}
    ours_ind = _primvar_array(curves_prim, "indirect", tc, (3,)) if lights is not None else None
    if ours_ind is not None and len(ours_ind) == counts.sum():
        ti, _, tse = ind(scene, lights, pos, nrm, b, sid, ex, tan)
        traced_ind = len(pick) * rays
        oi = at_samples(ours_ind)
        good = np.isfinite(ti).all(axis=1) & np.isfinite(oi).all(axis=1)
        if good.any():
            fr["indirect"] = _indirect_stats(oi[good], ti[good], tse[good])
            kd = {(int(c), int(j)): (float(o), float(t), float(e)) for (c, j), o, t, e, g in
                  zip(pick, _grey(oi), _grey(ti), tse, good) if g}
        if extra is not None:
            extra[(src, _time_value(tc), "curve_points_indirect" if along else "cvs_indirect")] = (pick, oi, ti, tse, baked)
    keyed[1].append(kd)
    result["frames"].append(fr)
    return traced, traced_ind


# The per-CV sections of a result: key, table title, what a line calls them.
_CV_SECTIONS = (("cvs", "per-CV ao (every curve)", "CVs"),
                ("curve_points", "ao along the curves (as read)", "curve points"))


def format_table(result) -> str:
    """The result as a plain-text table, one row per prim and frame."""
    t = result["truth"]
    lines = [f"hairgi verify: {result['samples']} samples/prim/frame, {result['rays']} rays/sample, seed {result['seed']}, "
             f"truth {t['backend']} ({t['embree']}): {t['rays_traced']} rays, scenes {t['build_seconds']:.1f} s, "
             f"tracing {t['trace_seconds']:.1f} s"]
    head = f"{'prim':<36} {'frame':>8} {'n':>5} {'ours':>6} {'truth':>6} {'MAE':>6} {'RMS':>6} {'p95':>6} {'bias':>7} {'noise':>6}"
    lines += [head, "-" * len(head)]
    for r in result["prims"]:
        for f in r["frames"]:
            t = "default" if f.get("time") is None else f"{f['time']:g}"
            if f.get("n", 0) == 0:
                lines.append(f"{r['prim']:<36} {t:>8} {0:>5}  {f.get('error', 'no samples')}")
                continue
            lines.append(f"{r['prim']:<36} {t:>8} {f['n']:>5} {f['ours_mean']:6.3f} {f['truth_mean']:6.3f} "
                         f"{f['mae']:6.3f} {f['rms']:6.3f} {f['p95']:6.3f} {f['bias']:+7.3f} {f['noise_rms']:6.3f}")
    temps = [(r["prim"], t) for r in result["prims"] for t in r["temporal"] if t.get("n", 0) > 0]
    if temps:
        lines += ["", f"{'temporal stability':<36} {'frames':>13} {'n':>5} {'|Δ| ours':>9} {'|Δ| truth':>9} {'ratio':>6} {'noise≤':>7}"]
        for prim, t in temps:
            ratio = t["flicker_ratio"] if t["flicker_ratio"] is not None else float("inf")
            lines.append(f"{prim:<36} {t['from']:>6g}→{t['to']:<6g} {t['n']:>5} {t['ours_mean_abs_delta']:9.4f} "
                         f"{t['truth_mean_abs_delta']:9.4f} {ratio:6.2f} {t['truth_delta_noise_bound']:7.4f}")
    ind_rows = [(r["prim"], f) for r in result["prims"] for f in r["frames"] if f.get("indirect")]
    if ind_rows:
        lines += ["", f"{'indirect (mean of R, G, B)':<36} {'frame':>8} {'n':>5} {'ours':>7} {'truth':>7} {'MAE':>7} "
                      f"{'relMAE':>7} {'bias':>8} {'relbias':>8} {'noise':>7}"]
        for prim, f in ind_rows:
            lines.append(_ind_line(prim, f["time"], f["indirect"]))
    ind = result.get("indirect") or {}
    if ind.get("error"):
        lines.append(f"indirect not verified: {ind['error']}")
    for name, title, tag in _CV_SECTIONS:
        cv = result.get(name)
        if not cv:
            continue
        lines += ["", f"{title:<36} {'frame':>8} {'n':>5} {'ours':>6} {'truth':>6} {'MAE':>6} {'RMS':>6} "
                      f"{'p95':>6} {'bias':>7} {'noise':>6}  baked / unbaked MAE"]
        for r in cv["prims"]:
            for f in r["frames"]:
                t = "default" if f.get("time") is None else f"{f['time']:g}"
                a = f.get("ao")
                if not a:
                    lines.append(f"{r['prim']:<36} {t:>8} {0:>5}  {f.get('error', 'no samples')}")
                    continue
                parts = " / ".join(f"{a[k]['mae']:.3f} (n {a[k]['n']})" if k in a else "-" for k in ("baked", "unbaked"))
                lines.append(f"{r['prim']:<36} {t:>8} {a['n']:>5} {a['ours_mean']:6.3f} {a['truth_mean']:6.3f} "
                             f"{a['mae']:6.3f} {a['rms']:6.3f} {a['p95']:6.3f} {a['bias']:+7.3f} {a['noise_rms']:6.3f}  {parts}")
        for r in cv["prims"]:
            for f in r["frames"]:
                if f.get("indirect"):
                    lines.append(_ind_line(f"{r['prim']} {tag}", f["time"], f["indirect"]))
    for kind, o in result["overall"].items():
        extra = f", flicker ratio {o['flicker_ratio']:.2f}" if o.get("flicker_ratio") is not None else ""
        lines.append(f"overall {kind}: n {o['n']}, MAE {o['mae']:.4f}, RMS {o['rms']:.4f}, bias {o['bias']:+.4f}, "
                     f"noise {o['noise_rms']:.4f}{extra}")
        if o.get("indirect"):
            lines.append(f"overall {kind} indirect: {_ind_overall(o['indirect'])}")
    for name, _, tag in _CV_SECTIONS:
        for what, o in ((result.get(name) or {}).get("overall") or {}).items():
            if what == "ao":
                extra = f", flicker ratio {o['flicker_ratio']:.2f}" if o.get("flicker_ratio") is not None else ""
                lines.append(f"overall {tag} ao: n {o['n']}, MAE {o['mae']:.4f}, RMS {o['rms']:.4f}, bias {o['bias']:+.4f}, "
                             f"noise {o['noise_rms']:.4f}{extra}")
            else:
                lines.append(f"overall {tag} indirect: {_ind_overall(o)}")
    lines.append(f"({result['seconds']:.1f} s)")
    return "\n".join(lines)


def _rel(x):
    return "-" if x is None else f"{100 * x:+.1f}%"


def _ind_line(prim, time, f):
    t = "default" if time is None else f"{time:g}"
    rm = "-" if f.get("rel_mae") is None else f"{100 * f['rel_mae']:.1f}%"
    return (f"{prim:<36} {t:>8} {f['n']:>5} {f['ours_mean']:7.4f} {f['truth_mean']:7.4f} {f['mae']:7.4f} {rm:>7} "
            f"{f['bias']:+8.4f} {_rel(f.get('rel_bias')):>8} {f['noise_rms']:7.4f}")


def _ind_overall(o):
    rm = "-" if o.get("rel_mae") is None else f"{100 * o['rel_mae']:.1f}%"
    extra = f", flicker ratio {o['flicker_ratio']:.2f}" if o.get("flicker_ratio") is not None else ""
    return (f"n {o['n']}, mean {o['ours_mean']:.4f} / truth {o['truth_mean']:.4f}, MAE {o['mae']:.4f} ({rm}), "
            f"bias {o['bias']:+.4f} ({_rel(o.get('rel_bias'))}), noise {o['noise_rms']:.4f}{extra}")


def check_available(truth="auto"):
    """Raises ImportError (saying why) when the ground truth ``truth`` cannot run."""
    resolve_truth(truth)


def for_report(result):
    """A :func:`verify` result trimmed for the run report's ``verify`` key: per
    prim and frame MAE, RMS, p95, bias, noise; the temporal section; overall;
    verify's own seconds."""
    keep = ("time", "n", "n_points", "mae", "rms", "p95", "bias", "noise_rms", "ours_mean", "truth_mean", "error",
            "indirect")
    prims = [{"prim": r["prim"], "kind": r["kind"], **({"source": r["source"]} if "source" in r else {}),
              "frames": [{k: f[k] for k in keep if k in f} for f in r["frames"]], "temporal": r["temporal"],
              **({"temporal_indirect": r["temporal_indirect"]} if "temporal_indirect" in r else {})}
             for r in result["prims"]]
    out = {"format": result["format"], "samples": result["samples"], "rays": result["rays"], "seed": result["seed"],
           "max_distance": result["max_distance"], "truth": result["truth"], "prims": prims, "overall": result["overall"],
           "seconds": result["seconds"]}
    if "indirect" in result:
        out["indirect"] = result["indirect"]
    for name, *_ in _CV_SECTIONS:
        if name in result:
            out[name] = result[name]
    return out


def after_bake(input_stage, output, samples, rays=DEFAULT_RAYS, seed=0, max_distance=None, truth="auto", cvs=0,
               curve_points=0):
    """``hairgi bake --verify``: :func:`verify` on the output just baked (the
    saved file's path, or the in-memory ``Sdf.Layer``; it sublayers the input)
    against ``input_stage``; returns :func:`for_report` of it."""
    if isinstance(output, str):
        cached = Sdf.Layer.Find(output)
        if cached:
            cached.Reload()  # an earlier bake's layer of the same path, still open in this process
        output_stage = Usd.Stage.Open(output)
    else:
        output_stage = Usd.Stage.Open(output)
    return for_report(verify(input_stage, output_stage, samples=samples, rays=rays, seed=seed,
                             max_distance=max_distance, truth=truth, cvs=cvs, curve_points=curve_points))


def summary_line(section) -> str:
    """One line: overall MAE / RMS / bias per kind, flicker ratio, seconds."""
    parts = []
    for kind, o in section["overall"].items():
        text = f"{kind} MAE {o['mae']:.4f} RMS {o['rms']:.4f} bias {o['bias']:+.4f} (n {o['n']})"
        if o.get("flicker_ratio") is not None:
            text += f" flicker {o['flicker_ratio']:.2f}"
        oi = o.get("indirect")
        if oi:
            text += (f", indirect rel. MAE {_rel(oi.get('rel_mae'))[1:]} rel. bias {_rel(oi.get('rel_bias'))}")
        parts.append(text)
    for name, _, tag in _CV_SECTIONS:
        for what, o in ((section.get(name) or {}).get("overall") or {}).items():
            if what == "ao":
                parts.append(f"{tag} ao MAE {o['mae']:.4f} bias {o['bias']:+.4f} (n {o['n']})"
                             + (f" flicker {o['flicker_ratio']:.2f}" if o.get("flicker_ratio") is not None else ""))
            else:
                parts.append(f"{tag} indirect rel. MAE {_rel(o.get('rel_mae'))[1:]} rel. bias {_rel(o.get('rel_bias'))}")
    t = section.get("truth") or {}
    return (f"hairgi: verify ({section['samples']} samples, {section['rays']} rays, seed {section['seed']}, "
            f"truth {t.get('backend')}): "
            + ("; ".join(parts) or "nothing to compare") + f" ({section['seconds']:.1f} s)")


def build_parser():
    p = argparse.ArgumentParser(prog="hairgi verify", description="Compare a bake's AO with Embree ray-traced ground truth.")
    p.add_argument("input", help="the USD scene that was baked")
    p.add_argument("output", help="the layer hairgi bake wrote")
    p.add_argument("--samples", type=int, default=DEFAULT_SAMPLES, help=f"points per prim and frame (default: {DEFAULT_SAMPLES})")
    p.add_argument("--rays", type=int, default=DEFAULT_RAYS, help=f"rays per point (default: {DEFAULT_RAYS})")
    p.add_argument("--seed", type=int, default=0, help="seed of the point choice and the rays (default: 0)")
    p.add_argument("--bias", type=float, help="ray origin offset along the normal, scene units (default: 1e-5 of the scene diagonal)")
    p.add_argument("--max-distance", type=float, help="occluders farther than this are ignored, scene units (default: none; "
                                                      "set it to the bake's --max-distance if it used one)")
    p.add_argument("--truth", choices=TRUTHS, default="auto",
                   help="ground truth: native = Embree's round curves (needs a C compiler and the embreex wheel, or libembree-dev), tubes = "
                        "triangle tubes through embreex, auto = native where it can run, else tubes (default: auto)")
    p.add_argument("--cvs", type=int, default=0, metavar="N",
                   help="also score the per-CV ao / indirect of N random CVs per hair prim and frame, of every curve, "
                        "baked or not (default: 0, off)")
    p.add_argument("--curve-points", type=int, default=0, metavar="N",
                   help="also score N random points along the curves per hair prim and frame, of every curve, with "
                        "what a renderer reads there: the per-CV ao / indirect interpolated with the curve's basis "
                        "(default: 0, off)")
    p.add_argument("--no-indirect", action="store_true", help="score ao only, not indirect (colour bleeding)")
    p.add_argument("--light-samples", type=int, default=1, metavar="S",
                   help="shadow rays per light at each hit of the indirect truth (default: 1)")
    p.add_argument("--json", metavar="PATH", help="also write the result as JSON here")
    return p


def _open(path):
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path}: no such file")
    try:
        stage = Usd.Stage.Open(path)
    except Exception as exc:  # noqa: BLE001  pxr raises Tf.ErrorException
        from .usd_io import _first_line

        raise ValueError(f"{path}: not a USD file that usd-core can open ({_first_line(exc)})") from None
    if stage is None:
        raise ValueError(f"{path}: not a USD file that usd-core can open")
    return stage


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.samples <= 0 or args.rays <= 0:
        print("hairgi verify: error: --samples and --rays must be positive", file=sys.stderr)
        return 2
    if args.cvs < 0 or args.curve_points < 0 or args.light_samples <= 0:
        print("hairgi verify: error: --cvs and --curve-points must be ≥ 0 and --light-samples positive", file=sys.stderr)
        return 2
    try:
        inp, out = _open(args.input), _open(args.output)
        result = verify(inp, out, samples=args.samples, rays=args.rays, seed=args.seed, bias=args.bias,
                        max_distance=args.max_distance, truth=args.truth, indirect=not args.no_indirect,
                        cvs=args.cvs, light_samples=args.light_samples, curve_points=args.curve_points)
    except (OSError, ValueError, ImportError, MemoryError) as exc:
        print(f"hairgi verify: error: {exc}", file=sys.stderr)
        return 2
    except (RuntimeError, TypeError, IndexError, KeyError) as exc:  # pxr on a damaged output (a primvar of the wrong type, ...)
        from .usd_io import error_text

        print(f"hairgi verify: error: {args.output}: not a layer hairgi bake wrote, or damaged: {error_text(exc)}", file=sys.stderr)
        return 2
    result["input"], result["output"] = args.input, args.output
    line = fallback_line("hairgi verify", result)
    if line:
        print(line, file=sys.stderr)
    print(format_table(result))
    if args.json:
        from .usd_io import commit_files, remove_quietly, temp_path_beside

        tmp = temp_path_beside(args.json, ".json.tmp")
        try:
            with open(tmp, "w", encoding="utf-8") as f:
                json.dump(result, f, indent=1, allow_nan=False, default=lambda x: None)
            commit_files([(tmp, os.path.abspath(args.json))])
        except (OSError, ValueError) as exc:
            print(f"hairgi verify: error: --json {args.json}: {exc}", file=sys.stderr)
            return 2
        finally:
            remove_quietly(tmp)
    return 0


if __name__ == "__main__":
    sys.exit(main())
