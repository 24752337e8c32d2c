"""The whole run: read each frame, call the core, write the layer and the report."""

from __future__ import annotations

import json
import os
import sys
import threading
import time as _time
from dataclasses import dataclass

import numpy as np

from . import _core, units, usd_io
from . import preview as _preview
from .errors import InputError, StrictError

REPORT_FORMAT = "hairgi.report/1"
#: Image size of the screen-space density when the stage has no render settings
#: and the caller gives none.
DEFAULT_RESOLUTION = (1920, 1080)


@dataclass
class BakeResult:
    """What :func:`bake` returns.

    ``layer`` is the output ``Sdf.Layer`` (saved to ``out_path`` when one was
    given, anonymous otherwise: a live pipeline step can add it as a sublayer);
    ``report`` is the run report as a dict (the JSON of ``--report``).
    """

    layer: object
    report: dict
    out_path: str | None


def _stderr_is_terminal():
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):
        return False


def bake(
    stage,
    out: str | None = None,
    *,
    hair=(),
    collide=(),
    camera: str | None = None,
    frames: str | None = None,
    reference_frame: float | None = None,
    resolution=None,
    params: dict | None = None,
    threads: int = 0,
    report: str | None = None,
    progress: bool | None = None,
    strict: bool = False,
    input_path: str | None = None,
    preview: str | None = None,
    preview_width: int = 960,
    verify_samples: int | None = None,
    verify_rays: int | None = None,
    verify_truth: str | None = None,
    verify_cvs: int | None = None,
    verify_curve_points: int | None = None,
    preview_discs: str = "surfel",
    preview_hair: str = "curves",
    dome_pole: str | None = None,
) -> BakeResult:
    """Bakes hair points with AO and colour bleeding for an open ``Usd.Stage``.

    Arguments:
        stage: an open ``Usd.Stage`` (it is only read, never edited).
        out: path of the output layer (``.usda`` or ``.usdc``/``.usd``), written
            atomically; ``None`` keeps the layer in memory only.
        hair, collide: prim paths; each selects the BasisCurves (hair) or Mesh
            (fade targets) prims at and below it. Empty: all of them.
        camera: camera prim path; default: the stage's only camera, else the
            render settings' camera, else none (world-space spacing).
        frames: ``"A:B[:step]"`` or ``"f1,f2,..."``; default: the stage's
            start..end time codes, else the default time.
        reference_frame: where sample positions are fixed; default: the stage's
            startTimeCode if authored, else the first frame computed.
        resolution: ``(width, height)`` when the stage has no render settings;
            ``None``: 1920 x 1080 (the report's ``scene.resolution`` says which was used).
        params: the core's parameters, ``{"bake": {...}, "filter": {...}, ...}``
            (see ``schemas/params.schema.json``); unknown keys are an error.
        threads: worker threads (0: all cores). Results do not depend on it.
        report: path of the JSON run report, written atomically.
        progress: show progress on stderr (default: when stderr is a terminal).
        strict: raise ``StrictError`` (and write nothing) if anything in the
            input had to be skipped.
        input_path: the file the output sublayers (default: the stage's root layer).
        preview: path of a preview image, ``.png`` or ``.exr`` (``hairgi.preview``);
            a run of ``#`` in the name gives one image per frame, else the first
            frame only. Written atomically after the layer.
        preview_width: width of the preview image (of each PNG panel), pixels.
        verify_samples: after the bake, compare ``verify_samples`` random points
            per output prim and frame with Embree ground truth
            (:func:`hairgi.verify.after_bake`, ``verify_rays`` rays each) and
            add the result to the report under ``verify``.
        verify_truth: the ground truth of ``verify_samples``: ``"auto"``
            (default), ``"native"`` or ``"tubes"`` (:func:`hairgi.verify.resolve_truth`).
        verify_cvs: with ``verify_samples``, also score the per-CV ``ao`` /
            ``indirect`` of that many random CVs per hair prim and frame
            (``hairgi verify --cvs``).
        verify_curve_points: with ``verify_samples``, also score that many
            random points along the curves per hair prim and frame with the
            per-CV values as a renderer interpolates them (``hairgi verify
            --curve-points``).
        preview_discs: ``"surfel"``: each hair point drawn as a disc of its area
            (diameter ``max(width, 2 sqrt(area / pi))``, facing its normal);
            ``"width"``: as the disc of its projected width only (with
            ``preview_hair="points"``).
        preview_hair: ``"curves"``: every hair curve drawn as a ribbon of its
            width, shaded by the transfer stage's per-CV ``ao`` / ``indirect``;
            ``"points"``: the baked hair points as discs (``preview_discs``).
        dome_pole: the top pole of a plain ``DomeLight`` (not ``DomeLight_1``):
            ``"y"`` (UsdLux's definition) or ``"z"``; ``None``: ``"y"``, with a
            warning for an unrotated one in a Z-up stage.

    Returns:
        A :class:`BakeResult`.

    Raises:
        InputError: bad arguments or input that cannot be used safely.
        StrictError: ``strict`` and the input had problems.
    """
    t_run = _time.perf_counter()
    label = usd_io.stage_label(stage)
    if input_path is None:
        root = stage.GetRootLayer()
        input_path = root.realPath or root.identifier
    if out is not None:
        _check_output_path(out, input_path, label)
    if progress is None:
        progress = _stderr_is_terminal()
    resolution_given = resolution is not None
    if resolution is None:
        resolution = DEFAULT_RESOLUTION
    if dome_pole is not None and dome_pole not in ("y", "z"):
        raise InputError(f"--dome-pole {dome_pole!r}: expected y or z")
    try:
        width, height = (int(resolution[0]), int(resolution[1]))
    except (TypeError, ValueError, IndexError):
        raise InputError(f"resolution {resolution!r}: expected two positive integers") from None
    if width <= 0 or height <= 0:
        raise InputError(f"resolution {resolution!r}: expected two positive integers")
    params = dict(params or {})
    # bake.default_width and gi.bias: lengths in metres, in the stage's units (hairgi.units).
    scene_info = units.fill_defaults(stage, params)
    previewer = _preview.Preview(preview, params, stage, (width, height), preview_width, preview_discs,
                                  preview_hair) if preview else None
    if any(v is not None for v in (verify_samples, verify_rays, verify_truth, verify_cvs, verify_curve_points)):
        _check_verify(verify_samples, verify_rays, verify_truth, verify_cvs, verify_curve_points)
    try:
        session = _core.Session(json.dumps(params), int(threads), bool(progress))
    except ValueError as exc:
        raise InputError(f"parameters: {exc}") from None

    try:
        selection = usd_io.Selection(list(hair), list(collide), camera)
        times = usd_io.frame_times(stage, frames)
        ref_time = usd_io.reference_time(stage, times) if reference_frame is None else usd_io.time_code(reference_frame)
        index = usd_io.index_stage(stage, selection, ref_time)
        index.dome_pole = dome_pole
        index.default_width = json.loads(session.params_json())["bake"]["default_width"]
        scene_info["resolution"] = _resolution_info(index, (width, height), resolution_given)
        once: set = set()  # the warnings of the run said once, not once per frame (usd_io "once")
        warnings: list = []
        t0 = _time.perf_counter()
        ref_warnings: list = []
        session.progress_frame(f"plan at {_time_label(ref_time)}")
        session.progress_begin("read", 0)
        ref_frame = usd_io.read_frame(stage, index, ref_time, (width, height), ref_warnings)
        t_read = _time.perf_counter() - t0
        try:
            plan_report = json.loads(_in_worker(session.plan, ref_frame, t_read))
        except (ValueError, TypeError) as exc:  # a value the reader passed on that the core cannot take
            raise InputError(f"{label}: {exc}") from None
        # Reading: USD to numpy, then numpy to the core's frame (in the plan call).
        plan_report["read_seconds"] = t_read + plan_report.pop("convert_seconds", 0.0)
        ref_time_value = ref_frame["time"]
        plan_report["reference_frame"] = ref_time_value
        # The frame at the reference time (usually the first) is not read again.
        shared = (ref_frame, ref_warnings) if any(tc == ref_time for tc in times) else None
        del ref_frame

        out_layer = usd_io.OutputLayer(stage, out or "", input_path)
        run_info = {
            "version": _core.__version__,
            "referenceFrame": "default" if ref_time_value is None else ref_time_value,
            "params": session.params_json(),
            # What was baked and from where: chunks of one shot must agree (hairgi stitch).
            "selection": json.dumps({
                "hair": sorted(str(p) for p in selection.hair),
                "collide": sorted(str(p) for p in selection.collide),
                "camera": str(index.camera.GetPath()) if index.camera is not None else None,
                "resolution": [width, height],
            }, sort_keys=True),
        }
        explicit = {str(p) for p in selection.hair}
        frame_reports = []
        for i_frame, tc in enumerate(times):
            session.progress_frame(f"frame {_time_label(tc)} ({i_frame + 1}/{len(times)})")
            t0 = _time.perf_counter()
            read_stats = None
            session.progress_begin("read", 0)
            if shared is not None and tc == ref_time:
                (frame, frame_warnings), shared = shared, None
                read_stats = {"shared_with_plan": True}  # read once, for the plan (plan.read_seconds)
            else:
                frame_warnings = []
                frame = usd_io.read_frame(stage, index, tc, (width, height), frame_warnings)
            t_read = _time.perf_counter() - t0
            frame_label = "default" if frame["time"] is None else f"{frame['time']:g}"
            try:
                result = _in_worker(session.run_frame, frame, frame_label, t_read)
            except (ValueError, TypeError) as exc:
                raise InputError(f"{label} at {frame_label}: {exc}") from None
            rep = json.loads(result["report"])
            for skipped in rep.get("skipped_prims", []):
                if skipped["prim"] in explicit:
                    raise InputError(f"{label}: {skipped['message']}")
            t0 = _time.perf_counter()
            n_written = sum(len(h["p"]) for h in result["hair"])
            session.progress_begin("write", n_written)
            for h in result["hair"]:
                out_layer.write_hair(h["name"], tc, h, run_info)
                not_written = out_layer.write_hair_cvs(h["name"], tc, h.get("cv_ao"), h.get("cv_indirect"))
                if not_written:
                    rep["skipped_stages"].append({"stage": "transfer", "reason": not_written})
            for m in result["meshes"]:
                not_written = out_layer.write_mesh(m["name"], tc, m.get("ao"), m.get("indirect"), m.get("environment"))
                if not_written:
                    rep["skipped_stages"].append({"stage": "mesh results", "reason": not_written})
            t_write = _time.perf_counter() - t0
            session.progress_end("write", n_written, n_written, t_write)
            rep["time"] = frame["time"]
            read_stage = {"stage": "read", "seconds": t_read + result.get("convert_seconds", 0.0),
                          "n_in": sum(len(h["points"]) for h in frame["hair"]),
                          "n_out": sum(len(h["points"]) for h in frame["hair"])}
            if read_stats is not None:
                read_stage["stats"] = read_stats
            rep["stages"].insert(0, read_stage)
            rep["stages"].append({"stage": "write", "seconds": t_write,
                                  "n_in": sum(len(h["p"]) for h in result["hair"]),
                                  "n_out": sum(len(h["p"]) for h in result["hair"])})
            if previewer is not None and previewer.wants(i_frame):
                session.progress_begin("preview", 0)
                rep["stages"].append(previewer.render(session, frame, result))
                last = rep["stages"][-1]
                session.progress_end("preview", last["n_in"], last["n_out"], last["seconds"])
            rep["warnings"] = _once(frame_warnings, once) + rep.get("warnings", [])
            warnings.extend(rep["warnings"])
            frame_reports.append(rep)
            del frame, result  # before the next frame is read

        run_report = {
            "format": REPORT_FORMAT,
            "version": _core.__version__,
            "input": input_path or label,
            "output": os.path.abspath(out) if out else None,
            "threads": int(threads),
            "params": json.loads(session.params_json()),
            "frames": [f["time"] for f in frame_reports],
            "plan": plan_report,
            "left_out": index.left_out,
            "camera": str(index.camera.GetPath()) if index.camera is not None else None,
            "scene": scene_info,
            "frame_reports": frame_reports,
            "n_warnings": len(warnings),
            "seconds": 0.0,
        }
        if strict and (warnings or any(f.get("skipped_prims") for f in frame_reports)):
            first = (warnings or [f["skipped_prims"][0] for f in frame_reports if f.get("skipped_prims")])[0]
            raise StrictError(f"{label}: --strict and the input has problems, first: {_warning_text(first)}")
        out_layer.finish()
        run_report["seconds"] = _time.perf_counter() - t_run
        # The layer, the preview images and the report go to temporary files beside
        # their paths and are renamed together at the end: an error or an interrupt (SIGINT, SIGTERM)
        # before that leaves nothing at either path, and removes the temporary files.
        temps = []
        session.progress_frame("after the bake")
        try:
            if out:
                session.progress_begin("save", 0)
                t0 = _time.perf_counter()
                temps.append((usd_io.export_layer_temp(out_layer.layer, out), os.path.abspath(out)))
                session.progress_end("save", 0, 0, _time.perf_counter() - t0)
            if previewer is not None:
                temps.extend(previewer.write_temps())
                run_report["preview"] = previewer.records
            if verify_samples is not None:
                from . import verify as _verify

                session.progress_begin("verify", 0)
                t0 = _time.perf_counter()
                # The saved layer (beside OUT, so its relative sublayer resolves as OUT's will).
                run_report["verify"] = _verify.after_bake(
                    stage, temps[0][0] if out else out_layer.layer, int(verify_samples), int(verify_rays or _verify.DEFAULT_RAYS),
                    max_distance=run_report["params"]["gi"]["max_distance"], truth=verify_truth or "auto",
                    cvs=int(verify_cvs or 0), curve_points=int(verify_curve_points or 0))
                session.progress_end("verify", int(verify_samples), int(verify_samples), _time.perf_counter() - t0)
            if report:
                temps.append((write_json_temp(report, run_report), os.path.abspath(report)))
            usd_io.commit_files(temps)
        finally:
            for tmp, _ in temps:
                usd_io.remove_quietly(tmp)
        return BakeResult(out_layer.layer, run_report, os.path.abspath(out) if out else None)
    finally:
        session.progress_close()  # the status line blanked, whatever happened


def _once(warnings, seen):
    """``warnings`` without those the run already gave (the reader marks a fact of
    the scene, as a prim without widths, with a ``once`` key)."""
    out = []
    for w in warnings:
        key = w.pop("once", None)
        if key is not None:
            if key in seen:
                continue
            seen.add(key)
        out.append(w)
    return out


def _resolution_info(index, size, given):
    """What the report says of the image size the density used."""
    width, height = index.resolution or size
    if index.resolution is not None:
        source, note = "render settings", f"{index.resolution_prim}.resolution"
    elif given:
        source, note = "argument", "no usable render settings: the resolution given (--resolution) used"
    else:
        source, note = "default", (f"no render settings: the default {width} x {height} used (--resolution sets it)"
                                   + ("" if index.camera is not None else "; no camera, so it sets no density"))
    return {"width": int(width), "height": int(height), "source": source, "note": note}


def _time_label(tc):
    """A time code as the progress display names it: ``1``, ``12.5``, ``default``."""
    return "default" if tc.IsDefault() else f"{tc.GetValue():g}"


CORE_THREAD = "hairgi-core"


def _in_worker(fn, *args):
    """``fn(*args)`` (a long call into the core) on a worker thread, the main
    thread waiting for it: a signal's handler (SIGINT's KeyboardInterrupt, the
    command line's SIGTERM) then runs at once, not when the frame is done. The
    interrupted call runs on to its end in the background and is thrown away.
    The thread is not a daemon: an interpreter that exits while the core still
    runs waits for it, instead of finalising under it (a thread coming back
    from the core into a finalised interpreter is torn down by a forced unwind
    that aborts the process). The command line does not wait: it leaves with
    ``os._exit`` once its temporary files are gone (``cli.main``)."""
    if threading.current_thread() is not threading.main_thread():
        return fn(*args)
    box = {}

    def target():
        try:
            box["value"] = fn(*args)
        except BaseException as exc:  # handed to the main thread as is
            box["error"] = exc

    worker = threading.Thread(target=target, name=CORE_THREAD, daemon=False)
    worker.start()
    worker.join()  # interruptible: lock waits return to run signal handlers
    if "error" in box:
        raise box["error"]
    return box["value"]


def _check_verify(samples, rays, truth=None, cvs=None, curve_points=None):
    """Before any work: ``verify_samples`` / ``verify_rays`` / ``verify_truth`` /
    ``verify_cvs`` / ``verify_curve_points`` usable and the ground truth able
    to run."""
    if samples is None:
        flag = next(f for f, v in (("--verify-rays", rays), ("--verify-truth", truth), ("--verify-cvs", cvs),
                                   ("--verify-curve-points", curve_points)) if v is not None)
        raise InputError(f"{flag}: needs --verify N")
    for name, value in (("--verify-cvs", cvs), ("--verify-curve-points", curve_points)):
        if value is not None and (not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 0):
            raise InputError(f"{name} {value!r}: expected an integer ≥ 0")
    if truth is not None and truth not in ("auto", "native", "tubes"):
        raise InputError(f"--verify-truth {truth!r}: expected auto, native or tubes")
    for name, value in (("--verify", samples), ("--verify-rays", rays)):
        if value is not None and (not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value <= 0):
            raise InputError(f"{name} {value!r}: expected a positive integer")
    from . import verify as _verify

    try:
        _verify.check_available(truth or "auto")
    except ImportError as exc:
        raise InputError(f"--verify: {exc}") from None


def _warning_text(w):
    where = w.get("prim", "")
    if w.get("attribute"):
        where += f".{w['attribute']}"
    if w.get("curve") is not None:
        where += f" curve {w['curve']}"
    return f"{where}: {w.get('message', '')}"


def _check_output_path(out, input_path, label):
    ext = os.path.splitext(out)[1].lower()
    if ext not in (".usda", ".usdc", ".usd"):
        raise InputError(f"--out {out}: the output must end in .usda, .usdc or .usd")
    if input_path and os.path.exists(out) and os.path.samefile(out, input_path):
        raise InputError(f"--out {out}: is the input {label}; hairgi never overwrites its input")
    out_dir = os.path.dirname(os.path.abspath(out))
    if not os.path.isdir(out_dir):
        raise InputError(f"--out {out}: folder {out_dir} does not exist")


def write_json_temp(path, data):
    """``data`` as JSON in a new temporary file beside ``path``; returns its path."""
    tmp = usd_io.temp_path_beside(path, ".json.tmp")
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(data, f, indent=1, sort_keys=False, default=_json_default)
            f.write("\n")
    except BaseException:
        usd_io.remove_quietly(tmp)
        raise
    return tmp


def write_json_atomic(path, data):
    """``data`` as JSON at ``path``, through a temporary file renamed over it."""
    path = os.path.abspath(path)
    tmp = write_json_temp(path, data)
    try:
        usd_io.commit_files([(tmp, path)])
    finally:
        usd_io.remove_quietly(tmp)


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")
