"""Merging the layers of a shot baked in chunks of frames (``hairgi stitch``).

Frames are computed independently and the sample choice is fixed at the
reference frame (the stage's startTimeCode), so a shot can be baked on a farm
one chunk of frames per task (``hairgi bake --frames A:B``), each task writing
its own layer. :func:`stitch` merges those layers into one that equals a
single-process bake of the same frames: the same prims, the same time samples
and values, the same customData and layer metadata, and the input sublayered
relative to the output's folder.

The layers are merged with ``UsdUtils.StitchLayers``, which copies every spec
and unions time samples. Value clips would leave the chunks as separate files
held together by clip metadata: the result would compose the same values, but
would not be the same layer as a single-process run, and it would keep every
chunk file alive. Stitching makes one ordinary layer and is exact.

Before anything is written the chunks are checked to belong together: each must
be a hairgi bake (customData ``hairgi:version``/``hairgi:params``/
``hairgi:referenceFrame`` on its points prims), all must agree on those, on the
layer metadata and on the input they sublayer, no frame may be in two
chunks, and each sample id (``ids`` of the points prims) must name the same
curve parameter ``u`` in every chunk and frame. Any mismatch raises :class:`~hairgi.errors.InputError` naming the files.
"""

from __future__ import annotations

import json
import os
import time as _time
from dataclasses import dataclass

import numpy as np
from pxr import Sdf, UsdUtils

from . import usd_io
from .errors import InputError
from .run import REPORT_FORMAT, write_json_atomic

# Layer metadata every chunk writes from the input stage; all must agree.
_LAYER_METADATA = ("upAxis", "metersPerUnit", "startTimeCode", "endTimeCode", "framesPerSecond",
                   "timeCodesPerSecond", "defaultPrim")
# customData keys (under "hairgi") that say how a layer was computed.
_RUN_KEYS = ("version", "params", "referenceFrame")
# Compared too when present (the prim selection, camera and image size).
_OPTIONAL_RUN_KEYS = ("selection",)


@dataclass
class StitchResult:
    """What :func:`stitch` returns.

    ``layer`` is the merged ``Sdf.Layer`` (saved to ``out_path``), ``frames``
    the sorted time codes it holds, ``chunks`` the chunk paths in frame order,
    ``seconds`` the wall time of the whole call, ``report`` the merged run
    report (a dict) when the chunks' reports were given, else ``None``.
    """

    layer: object
    out_path: str
    frames: list
    chunks: list
    seconds: float
    report: dict | None = None


@dataclass
class _Chunk:
    path: str
    layer: object
    run: dict
    metadata: dict
    inputs: list
    times: list


def _open_chunk(path):
    if not os.path.isfile(path):
        raise InputError(f"{path}: no such file")
    try:
        # Opened as anonymous: never a stale copy from the layer registry.
        layer = Sdf.Layer.OpenAsAnonymous(path)
    except Exception as exc:  # pxr raises Tf.ErrorException
        raise InputError(f"{path}: not a USD layer that usd-core can open ({usd_io._first_line(exc)})") from None
    if layer is None:
        raise InputError(f"{path}: not a USD layer that usd-core can open")
    return layer


def _run_info(path, layer):
    """The ``hairgi:*`` customData of the chunk's points prims (one value set per layer)."""
    found = {}
    root = layer.GetPrimAtPath("/HairGI")
    if root is None:
        raise InputError(f"{path}: has no /HairGI prim: not a layer written by hairgi bake")

    def visit(spec):
        data = spec.customData.get("hairgi")
        if isinstance(data, dict) and all(k in data for k in _RUN_KEYS):
            key = tuple(str(data[k]) for k in _RUN_KEYS) + tuple(str(data.get(k)) for k in _OPTIONAL_RUN_KEYS)
            found.setdefault(key, str(spec.path))
        for child in spec.nameChildren:
            visit(child)

    visit(root)
    if not found:
        raise InputError(f"{path}: no prim under /HairGI has customData hairgi:version/params/referenceFrame: "
                         "not a layer written by hairgi bake")
    if len(found) > 1:
        (_, p1), (_, p2) = list(found.items())[:2]
        raise InputError(f"{path}: prims {p1} and {p2} were baked with different hairgi:params/version/referenceFrame/selection")
    return dict(zip(_RUN_KEYS + _OPTIONAL_RUN_KEYS, next(iter(found))))


def _inputs(path, layer):
    """The chunk's sublayers as absolute paths (relative ones are relative to the chunk's folder)."""
    out = []
    for sub in layer.subLayerPaths:
        if Sdf.Layer.IsAnonymousLayerIdentifier(sub):
            raise InputError(f"{path}: sublayers the in-memory layer {sub}: bake chunks to files from a file")
        if not os.path.isabs(sub):
            sub = os.path.join(os.path.dirname(os.path.abspath(path)), sub)
        out.append(os.path.normpath(sub))
    return out


def _chunk(path):
    layer = _open_chunk(path)
    pseudo = layer.pseudoRoot
    metadata = {k: pseudo.GetInfo(k) for k in _LAYER_METADATA if pseudo.HasInfo(k)}
    times = sorted(layer.ListAllTimeSamples())
    if not times:
        raise InputError(f"{path}: has no time samples (baked at the default time): there are no frames to stitch")
    return _Chunk(path, layer, _run_info(path, layer), metadata, _inputs(path, layer), times)


def _frame_list(times, limit=6):
    shown = ", ".join(f"{t:g}" for t in times[:limit])
    return shown + (f", ... ({len(times)} frames)" if len(times) > limit else "")


def _check_together(chunks):
    first = chunks[0]
    for c in chunks[1:]:
        for key in _RUN_KEYS + _OPTIONAL_RUN_KEYS:
            if c.run[key] != first.run[key]:
                raise InputError(f"{c.path}: hairgi:{key} differs from {first.path} "
                                 f"({c.run[key]!r} vs {first.run[key]!r}): chunks of one shot must be baked "
                                 "with the same parameters, version, reference frame, prims, camera and image size")
        if c.inputs != first.inputs:
            raise InputError(f"{c.path}: sublayers {c.inputs or 'nothing'}, {first.path} sublayers "
                             f"{first.inputs or 'nothing'}: chunks of one shot must be baked from the same input")
        for key in sorted(set(c.metadata) | set(first.metadata)):
            if c.metadata.get(key) != first.metadata.get(key):
                raise InputError(f"{c.path}: layer metadata {key} = {c.metadata.get(key)!r}, "
                                 f"{first.path} has {first.metadata.get(key)!r}: not chunks of one shot")
    seen = {}
    for c in chunks:
        real = os.path.realpath(c.path)
        if any(os.path.realpath(p) == real for p in seen):
            raise InputError(f"{c.path}: given twice")
        seen[c.path] = set(c.times)
    ordered = sorted(chunks, key=lambda c: c.times[0])
    for i, a in enumerate(ordered):
        for b in ordered[i + 1:]:
            both = sorted(seen[a.path] & seen[b.path])
            if both:
                raise InputError(f"{a.path} and {b.path} overlap: both hold frame(s) {_frame_list(both)}")
    return ordered


def _points_specs(layer):
    out = []

    def visit(spec):
        if spec.typeName == "Points":
            out.append(spec.path)
        for child in spec.nameChildren:
            visit(child)

    root = layer.GetPrimAtPath("/HairGI")
    if root is not None:
        visit(root)
    return out


def _check_ids(ordered):
    """Every sample id names the same ``u`` in every chunk and frame (``ids`` and
    ``primvars:hairgi:u`` of each points prim): chunks planned alike agree, chunks
    baked from a changed input or an older hairgi do not."""
    seen = {}  # prim path -> (sorted ids, their u as float32 bits, where first seen)
    for c in ordered:
        for prim in _points_specs(c.layer):
            ids_path, u_path = prim.AppendProperty("ids"), prim.AppendProperty("primvars:hairgi:u")
            p_path = prim.AppendProperty("points")
            times = c.layer.ListTimeSamplesForPath(p_path)
            if not times:
                raise InputError(f"{c.path}: {prim} is a Points prim without time-sampled points: not what hairgi bake writes")
            for t in times:
                ids = c.layer.QueryTimeSample(ids_path, t) if c.layer.GetAttributeAtPath(ids_path) else None
                if ids is None:
                    raise InputError(f"{c.path}: {prim}.ids has no value at frame {t:g}: baked by an older hairgi "
                                     "(without sample ids); rebake the chunk")
                n_points = _array(c, p_path, t, np.float32, 2)
                ids = _array(c, ids_path, t, np.int64, 1)
                u = _array(c, u_path, t, np.float32, 1)
                n_points = len(n_points)
                if len(ids) != n_points or len(u) != n_points:
                    raise InputError(f"{c.path}: {prim} at frame {t:g}: {len(ids)} ids and {len(u)} u for {n_points} points")
                order = np.argsort(ids, kind="stable")
                ids, bits = ids[order], u[order].view(np.uint32)
                if len(ids) > 1 and np.any(ids[1:] == ids[:-1]):
                    dup = int(ids[1:][ids[1:] == ids[:-1]][0])
                    raise InputError(f"{c.path}: {prim}.ids at frame {t:g}: id {dup} is given to two points")
                if str(prim) not in seen:
                    seen[str(prim)] = (ids, bits, f"{c.path} frame {t:g}")
                    continue
                ref_ids, ref_bits, where = seen[str(prim)]
                k = np.searchsorted(ref_ids, ids)
                known = k < len(ref_ids)
                known[known] = ref_ids[k[known]] == ids[known]
                differ = np.flatnonzero(known & (ref_bits[np.minimum(k, len(ref_ids) - 1)] != bits))
                if len(differ):
                    i = differ[0]
                    u_ref = ref_bits[k[i]:k[i] + 1].view(np.float32)[0]
                    raise InputError(f"{c.path}: {prim}.ids at frame {t:g}: id {int(ids[i])} is the sample at u = "
                                     f"{float(bits[i:i + 1].view(np.float32)[0]):.9g}, in {where} at u = {float(u_ref):.9g}: "
                                     f"the chunks were planned differently (was the input changed between the bakes?)")
                if not known.all():
                    merged = np.concatenate([ref_ids, ids[~known]])
                    merged_bits = np.concatenate([ref_bits, bits[~known]])
                    o = np.argsort(merged, kind="stable")
                    seen[str(prim)] = (merged[o], merged_bits[o], where)


def _array(chunk, path, t, dtype, ndim):
    """The time sample of ``path`` at ``t`` as a numpy array of ``ndim`` dimensions, or InputError."""
    value = chunk.layer.QueryTimeSample(path, t)
    try:
        arr = np.asarray(value)
        ok = arr.ndim == ndim and arr.dtype.kind in ("iu" if np.dtype(dtype).kind == "i" else "fiu")
    except Exception:  # noqa: BLE001
        ok = False
    if not ok:
        raise InputError(f"{chunk.path}: {path} at frame {t:g} is {type(value).__name__}, not what hairgi bake writes")
    return arr.astype(dtype)


def _check_values(chunks):
    """Every float in every chunk is finite, ``primvars:ao`` is in [0, 1], and an
    attribute has the same type in every chunk that has it: what a hairgi bake
    writes. A chunk edited or damaged since is refused, naming the attribute."""
    types = {}
    for c in chunks:
        paths = []
        c.layer.Traverse(Sdf.Path.absoluteRootPath, paths.append)
        for path in paths:
            if not path.IsPropertyPath():
                continue
            spec = c.layer.GetAttributeAtPath(path)
            if spec is None:
                continue
            type_name = str(spec.typeName)
            first = types.setdefault(str(path), (type_name, c.path))
            if first[0] != type_name:
                raise InputError(f"{c.path}: {path} is {type_name}, in {first[1]} it is {first[0]}: not chunks of one bake")
            try:
                values = [("default", spec.default)] if spec.default is not None else []
                values += [(f"frame {t:g}", c.layer.QueryTimeSample(path, t)) for t in c.layer.ListTimeSamplesForPath(path)]
            except Exception as exc:  # noqa: BLE001  pxr: a value a damaged .usdc cannot unpack
                raise InputError(f"{c.path}: {path} cannot be read ({usd_io._first_line(exc)}): a damaged chunk") from None
            for when, value in values:
                try:
                    arr = np.asarray(value, dtype=np.float64)
                except (TypeError, ValueError):
                    continue  # tokens, strings, asset paths
                if not np.all(np.isfinite(arr)):
                    raise InputError(f"{c.path}: {path} at {when} holds a value that is not finite: a damaged chunk")
                if path.name == "primvars:ao" and arr.size and not (arr.min() >= 0.0 and arr.max() <= 1.0):
                    raise InputError(f"{c.path}: {path} at {when} holds ao outside [0, 1]: a damaged chunk")


def _check_out(out, chunks):
    ext = os.path.splitext(out)[1].lower()
    if ext not in (".usda", ".usdc", ".usd"):
        raise InputError(f"{out}: the output must end in .usda, .usdc or .usd")
    out_dir = os.path.dirname(os.path.abspath(out))
    if not os.path.isdir(out_dir):
        raise InputError(f"{out}: folder {out_dir} does not exist")
    if os.path.exists(out):
        for c in chunks:
            if os.path.exists(c) and os.path.samefile(out, c):
                raise InputError(f"{out}: is one of the chunks; stitch never overwrites its input")
    return ext


def _load_reports(reports, ordered):
    """The chunks' run reports (``hairgi bake --report``), in chunk order; each matched to
    the chunk whose frames it lists, and checked against that chunk's parameters."""
    by_frames = {tuple(c.times): c for c in ordered}
    found = {}
    for path in reports:
        try:
            with open(path, encoding="utf-8") as f:
                rep = json.load(f)
        except (OSError, json.JSONDecodeError) as exc:
            raise InputError(f"--chunk-report {path}: {exc}") from None
        if not isinstance(rep, dict) or rep.get("format") != REPORT_FORMAT:
            raise InputError(f"--chunk-report {path}: not a hairgi run report (format {REPORT_FORMAT})")
        frames = tuple(float(t) for t in rep.get("frames", []) if t is not None)
        chunk = by_frames.get(frames)
        if chunk is None:
            raise InputError(f"--chunk-report {path}: frames {_frame_list(list(frames))} are not the frames of any chunk")
        if chunk.path in found:
            raise InputError(f"--chunk-report {path} and {found[chunk.path][0]}: both report {chunk.path}")
        if rep.get("params") != json.loads(chunk.run["params"]) or rep.get("version") != chunk.run["version"]:
            raise InputError(f"--chunk-report {path}: its params/version are not those of {chunk.path}")
        found[chunk.path] = (path, rep)
    missing = [c.path for c in ordered if c.path not in found]
    if missing:
        raise InputError(f"--chunk-report: no report for chunk(s) {', '.join(missing)}")
    return [found[c.path][1] for c in ordered]


def merge_reports(reports, out_path, seconds):
    """One run report for the stitched layer: the chunks' frame reports in frame order
    (the plan, left-out prims and camera are the first chunk's: every chunk planned at the
    same reference frame); ``seconds`` adds up the chunks' runs and the stitch."""
    first = reports[0]
    merged = {k: first[k] for k in first}
    merged["output"] = os.path.abspath(out_path)
    merged["frames"] = [t for r in reports for t in r["frames"]]
    merged["frame_reports"] = [f for r in reports for f in r["frame_reports"]]
    merged["n_warnings"] = sum(r["n_warnings"] for r in reports)
    merged["seconds"] = sum(r["seconds"] for r in reports) + seconds
    return merged


def stitch(out: str, chunks, *, frames: str | None = None, chunk_reports=(), report: str | None = None) -> StitchResult:
    """Merges layers baked from chunks of one shot's frames into ``out``.

    Arguments:
        out: the merged layer (``.usda`` or ``.usdc``/``.usd``), written
            atomically (a temporary file beside it, then a rename).
        chunks: paths of the layers ``hairgi bake --frames ...`` wrote, in any
            order.
        frames: when given (``A:B[:step]`` or ``f1,f2,...``, as ``--frames``),
            the chunks together must hold exactly these frames: a missing or
            an extra chunk is an error.
        chunk_reports: the chunks' ``--report`` files, one per chunk, in any
            order (each is matched to the chunk with its frames).
        report: with ``chunk_reports``, where to write their merge: one run
            report (``schemas/report.schema.json``) for the stitched layer,
            written atomically after the layer.

    Returns:
        A :class:`StitchResult`.

    Raises:
        InputError: a chunk is missing or unreadable, is not a hairgi bake,
            was baked with other parameters, version, reference frame or
            input than the others, or shares a frame with another; or the
            frames are not the ones asked for; or a chunk report is unreadable,
            missing, or not the report of a chunk. Nothing is written then.
    """
    t0 = _time.perf_counter()
    chunks = [str(c) for c in chunks]
    out = str(out)
    if not chunks:
        raise InputError("stitch: no chunk layers given")
    ext = _check_out(out, chunks)
    ordered = _check_together([_chunk(c) for c in chunks])
    _check_values(ordered)
    _check_ids(ordered)
    all_times = sorted(t for c in ordered for t in c.times)
    if frames is not None:
        wanted = [float(t) for t in usd_io.parse_frames(frames)]
        missing = sorted(set(wanted) - set(all_times))
        extra = sorted(set(all_times) - set(wanted))
        if missing:
            raise InputError(f"stitch: --frames {frames}: no chunk holds frame(s) {_frame_list(missing)}")
        if extra:
            raise InputError(f"stitch: --frames {frames}: the chunks also hold frame(s) {_frame_list(extra)}")

    if report and not chunk_reports:
        raise InputError(f"--report {report}: merging reports needs the chunks' reports (--chunk-report)")
    reports = _load_reports([str(r) for r in chunk_reports], ordered) if chunk_reports else None

    layer = Sdf.Layer.CreateAnonymous(ext)
    layer.TransferContent(ordered[0].layer)
    for c in ordered[1:]:
        try:
            UsdUtils.StitchLayers(layer, c.layer)
        except Exception as exc:  # noqa: BLE001  pxr raises Tf.ErrorException
            raise InputError(f"{c.path}: cannot be merged with {ordered[0].path}: {usd_io._first_line(exc)}") from None
    # The input, relative to the output's folder (as a single-process bake writes it).
    out_dir = os.path.dirname(os.path.abspath(out))
    layer.subLayerPaths.clear()
    for sub in ordered[0].inputs:
        layer.subLayerPaths.append(usd_io._rel_path(sub, out_dir))
    usd_io.save_layer_atomic(layer, out)
    seconds = _time.perf_counter() - t0
    merged = merge_reports(reports, out, seconds) if reports else None
    if report and merged is not None:
        write_json_atomic(report, merged)
    return StitchResult(layer, os.path.abspath(out), all_times, [c.path for c in ordered], seconds, merged)

