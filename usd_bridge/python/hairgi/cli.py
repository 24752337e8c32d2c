"""The ``hairgi`` command line. ``main()`` returns the exit code.

Exit codes: 0 success; 1 ``--strict`` found problems in the input; 2 an error
(bad arguments, unreadable input, input that cannot be used safely); 130 / 143
interrupted by SIGINT / SIGTERM (temporary files removed, nothing written).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading

from . import _core
from .errors import HairGIError, InputError, Interrupted, StrictError


def _resolution(text):
    try:
        w, h = text.lower().split("x")
        w, h = int(w), int(h)
        if w <= 0 or h <= 0:
            raise ValueError
        return (w, h)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected WIDTHxHEIGHT, e.g. 1920x1080") from None


def _set(params, stage, key, value):
    if value is not None:
        params.setdefault(stage, {})[key] = value


def _add_bake_args(p):
    p.add_argument("input", help="input USD file (never modified)")
    p.add_argument("--out", "-o", required=True, help="output layer, .usda or .usdc/.usd (written atomically)")
    p.add_argument("--report", help="write the JSON run report here (written atomically)")
    p.add_argument("--hair", action="append", default=[], metavar="PATH",
                   help="hair prim(s): BasisCurves at or below PATH; repeatable (default: every BasisCurves)")
    p.add_argument("--collide", action="append", default=[], metavar="PATH",
                   help="collision (fade target) mesh(es) at or below PATH; repeatable (default: every Mesh)")
    p.add_argument("--camera", metavar="PATH", help="camera prim (default: the only camera, else the render settings' camera)")
    p.add_argument("--frames", help="A:B[:step] (inclusive) or f1,f2,... (default: the stage's start..end, else the default time)")
    p.add_argument("--reference-frame", type=float, help="frame at which sample positions are fixed (default: startTimeCode, else the first frame)")
    p.add_argument("--resolution", type=_resolution, help="image size of the screen-space density when the stage has no render "
                   "settings (default: 1920x1080; the report's scene.resolution says which was used)")
    p.add_argument("--dome-pole", choices=("y", "z"), help="top pole of a plain DomeLight (not DomeLight_1, which says it with "
                   "poleAxis): y = +Y, as UsdLux defines it, z = +Z, what an exporter writing a Z-up stage without a "
                   "rotation on the dome means (default: y, with a warning for an unrotated DomeLight in a Z-up stage)")
    p.add_argument("--threads", type=int, default=0, help="worker threads, 0 = all cores (default: 0); results do not depend on it")
    p.add_argument("--strict", action="store_true", help="fail (exit 1, write nothing) if anything in the input had to be skipped")
    p.add_argument("--params", metavar="JSON", help="core parameters as a JSON file or string (see schemas/params.schema.json); flags override it")
    p.add_argument("--no-progress", action="store_true", help="no progress display on stderr")
    p.add_argument("--preview", metavar="PATH", help="also write an image of the result from the scene camera: .png (ao | indirect "
                   "side by side) or .exr (ao, indirect.R/G/B, R/G/B, A, Z, hair); a run of # (preview.####.png) gives one "
                   "per frame, else the first frame only")
    p.add_argument("--preview-width", type=int, default=960, metavar="PX", help="width of the preview (of each PNG panel), pixels (default: 960)")
    p.add_argument("--verify", type=int, metavar="N", help="after the bake, compare N random points per output prim and "
                   "frame with Embree ground truth (as hairgi verify) and add it to the report under 'verify'")
    p.add_argument("--verify-rays", type=int, metavar="K", help="rays per point of --verify (default: 256)")
    p.add_argument("--verify-truth", choices=("auto", "native", "tubes"), help="ground truth of --verify, as hairgi verify "
                   "--truth (default: auto: Embree's native round curves where they can run, else tubes)")
    p.add_argument("--verify-cvs", type=int, metavar="N", help="with --verify: also score the per-CV ao / indirect of N "
                   "random CVs per hair prim and frame, of every curve (as hairgi verify --cvs; default: 0)")
    p.add_argument("--verify-curve-points", type=int, metavar="N", help="with --verify: also score N random points along "
                   "the curves per hair prim and frame with the per-CV ao / indirect as a renderer interpolates them (as "
                   "hairgi verify --curve-points; default: 0)")
    p.add_argument("--preview-discs", choices=("surfel", "width"), default="surfel",
                   help="hair points in the preview: surfel = a disc of the point's area (diameter max(width, 2 sqrt(area/pi)), facing the "
                   "point's normal); width = the disc of the hair width (default: surfel); used with --preview-hair points")
    p.add_argument("--preview-hair", choices=("curves", "points"), default="curves",
                   help="hair in the preview: curves = every hair curve as a camera-facing ribbon of its width (at least a "
                   "pixel, antialiased by coverage) shaded by the per-CV ao / indirect of the transfer stage; points = the "
                   "baked hair points as discs (--preview-discs) (default: curves)")
    g = p.add_argument_group("bake")
    g.add_argument("--curve-fraction", type=float, help="fraction of curves baked, chosen by a seeded hash of their identity (default: 0.15)")
    g.add_argument("--pixels-per-point", type=float, help="screen pixels of curve length per point (default: 3)")
    g.add_argument("--spacing", type=float, help="world-space point spacing when there is no camera, scene units (default: derived from the hair)")
    g.add_argument("--seed", type=int, help="seed of the curve choice (default: 0)")
    g = p.add_argument_group("filter")
    g.add_argument("--no-filter", action="store_true", help="skip the filter and normals stages (keep every baked point)")
    g.add_argument("--radius", type=float, help="field radius R, scene units (default: derived from the hair)")
    g.add_argument("--interior-threshold", type=float, help="|V| / total weight below which a point is interior and dropped (default: 0.3)")
    g.add_argument("--volume-threshold", type=float, help="a point is interior only where its neighbourhood is a volume: smallest spread eigenvalue / trace at least this (default: 0.1; 0 = the poster's plain test)")
    g.add_argument("--thin-spacing", type=float, help="minimum spacing of kept points, as a fraction of R (default: 0.1)")
    g.add_argument("--eval-spacing", type=float, help="evaluate the field only on points this fraction of R apart (default: 0.25; 0 = exact)")
    g.add_argument("--neighbour-fraction", type=float, help="fraction of neighbours sampled per distance shell (default: 1 = exact)")
    g = p.add_argument_group("fade")
    g.add_argument("--no-fade", action="store_true", help="skip the fade stage")
    g.add_argument("--fade-distance", type=float, help="distance to a collision mesh at which hair is fully present, scene units (default: derived)")
    g = p.add_argument_group("gi")
    g.add_argument("--no-gi", action="store_true", help="skip the GI stage (no ao / indirect)")
    g.add_argument("--gi", choices=["approx", "exact"], help="approx: octree + clusters + micro-buffer; exact: every disc (default: approx)")
    g.add_argument("--max-solid-angle", type=float, help="cluster solid-angle threshold, steradians (default: 0.05)")
    g.add_argument("--microbuffer", type=int, help="micro-buffer resolution, pixels per cube face side (default: 12)")
    g.add_argument("--bias", type=float, help="receiver offset along its normal, scene units (default: 0.01 mm, converted "
                   "with the stage's metersPerUnit: 0.001 in centimetres)")
    g.add_argument("--max-distance", type=float, help="occluders further than this are ignored, scene units (default: no limit)")
    g.add_argument("--falloff", choices=["none", "exponential", "polynomial"], help="distance falloff of occlusion (default: none)")
    g.add_argument("--falloff-power", type=float, help="rate or exponent of --falloff (default: 1)")
    g.add_argument("--cone-angle", type=float, help="half-angle of the gathered cone about the normal, degrees (default: 90)")
    g.add_argument("--no-clamp", action="store_true", help="sum overlapping occluders instead of clamping (faster, over-darkens dense hair)")
    g.add_argument("--no-sort-bleeding", action="store_true", help="average colour bleeding per pixel instead of sorting it by depth")
    g.add_argument("--bounces", type=int, help="bounces of colour bleeding (default: 1)")
    g.add_argument("--mesh-spacing", type=float, help="surfel spacing on meshes, scene units (default: derived from the triangles)")
    g.add_argument("--light-samples", type=int, help="shadow rays per light and surfel for soft lights (default: 16)")
    g.add_argument("--bent-normals", action="store_true", default=None, help="write the unoccluded direction as primvars:hairgi:bentNormal")
    g.add_argument("--hair-model", choices=("strands", "discs"), help="hair occludes as the strand pieces it stands for, or as opaque discs facing the normal (before 0.2) (default: strands)")
    g.add_argument("--no-near-field", action="store_true", help="near receivers see only the baked strands, not every strand of the hair")
    g.add_argument("--no-occlude-dropped", action="store_true", help="points the filter drops do not occlude (interior area dropped, thinned area moved to the survivor; before 0.2)")
    g = p.add_argument_group("transfer")
    g.add_argument("--no-transfer", action="store_true", help="do not write ao / indirect onto the hair CVs (primvars of an over of each BasisCurves prim)")
    g.add_argument("--transfer-k", type=int, help="cloud points interpolated per CV (default: 8)")
    g.add_argument("--transfer-kernel", choices=["shepard", "smooth"], help="shepard: interpolating; smooth: averaging (default: shepard)")
    g.add_argument("--curve-receivers", type=float, metavar="RATIO",
                   help="GI receivers on the curves, as a multiple of the hair points (default 0: none); "
                        "large enough for one at every CV (16) makes the per-CV values as accurate as the points, at that many times the GI's cost")
    return p


def _params_from_args(args):
    params = {}
    if args.params:
        text = args.params
        try:
            if text.lstrip().startswith("{"):
                params = json.loads(text)
            else:
                with open(text, encoding="utf-8") as f:
                    params = json.load(f)
        except (OSError, json.JSONDecodeError) as exc:
            raise InputError(f"--params {text}: {exc}") from None
        if not isinstance(params, dict):
            raise InputError(f"--params {text}: expected a JSON object")
    _set(params, "bake", "curve_fraction", args.curve_fraction)
    _set(params, "bake", "pixels_per_point", args.pixels_per_point)
    _set(params, "bake", "spacing", args.spacing)
    _set(params, "bake", "seed", args.seed)
    _set(params, "filter", "radius", args.radius)
    _set(params, "filter", "interior_threshold", args.interior_threshold)
    _set(params, "filter", "volume_threshold", args.volume_threshold)
    _set(params, "filter", "thin_spacing", args.thin_spacing)
    _set(params, "filter", "eval_spacing", args.eval_spacing)
    _set(params, "filter", "neighbour_fraction", args.neighbour_fraction)
    _set(params, "fade", "distance", args.fade_distance)
    _set(params, "gi", "mode", args.gi)
    _set(params, "gi", "max_solid_angle", args.max_solid_angle)
    _set(params, "gi", "resolution", args.microbuffer)
    _set(params, "gi", "bias", args.bias)
    _set(params, "gi", "max_distance", args.max_distance)
    _set(params, "gi", "falloff", args.falloff)
    _set(params, "gi", "falloff_power", args.falloff_power)
    _set(params, "gi", "cone_angle", args.cone_angle)
    _set(params, "gi", "clamp", False if args.no_clamp else None)
    _set(params, "gi", "sort_bleeding", False if args.no_sort_bleeding else None)
    _set(params, "gi", "bounces", args.bounces)
    _set(params, "gi", "mesh_spacing", args.mesh_spacing)
    _set(params, "gi", "light_samples", args.light_samples)
    _set(params, "gi", "bent_normals", args.bent_normals)
    _set(params, "gi", "hair", args.hair_model)
    _set(params, "gi", "near_field", False if args.no_near_field else None)
    _set(params, "gi", "occlude_dropped", False if args.no_occlude_dropped else None)
    _set(params, "transfer", "k", args.transfer_k)
    _set(params, "transfer", "kernel", args.transfer_kernel)
    _set(params, "transfer", "curve_receivers", args.curve_receivers)
    for flag, stage in (("no_filter", "filter"), ("no_fade", "fade"), ("no_gi", "gi"), ("no_transfer", "transfer")):
        if getattr(args, flag):
            params.setdefault("stages", {})[stage] = False
    return params


def _cmd_bake(args):
    from . import usd_io
    from .run import bake

    params = _params_from_args(args)
    stage = usd_io.open_stage(args.input)
    result = bake(
        stage,
        args.out,
        hair=args.hair,
        collide=args.collide,
        camera=args.camera,
        frames=args.frames,
        reference_frame=args.reference_frame,
        resolution=args.resolution,
        params=params,
        threads=args.threads,
        report=args.report,
        progress=False if args.no_progress else None,
        strict=args.strict,
        input_path=args.input,
        preview=args.preview,
        preview_width=args.preview_width,
        verify_samples=args.verify,
        verify_rays=args.verify_rays,
        verify_truth=args.verify_truth,
        verify_cvs=args.verify_cvs,
        verify_curve_points=args.verify_curve_points,
        preview_discs=args.preview_discs,
        preview_hair=args.preview_hair,
        dome_pole=args.dome_pole,
    )
    rep = result.report
    n_points = [sum(s["n_out"] for s in f["stages"] if s["stage"] == "write") for f in rep["frame_reports"]]
    print(f"hairgi: wrote {result.out_path} ({len(rep['frames'])} frame(s), {max(n_points, default=0)} points at most per frame, "
          f"{rep['n_warnings']} warning(s), {rep['seconds']:.2f} s)")
    res = rep.get("scene", {}).get("resolution")
    if res and res["source"] == "default" and rep.get("camera"):
        print(f"hairgi: resolution {res['width']} x {res['height']}: {res['note']}")
    for f in rep["frame_reports"][:1]:
        for s in f.get("skipped_stages", []):
            print(f"hairgi: skipped {s['stage']}: {s['reason']}")
    for image in rep.get("preview", []):
        print(f"hairgi: preview {image['path']} ({image['width']} x {image['height']} per panel, camera {image['camera']})")
    if "verify" in rep:
        from .verify import fallback_line, summary_line

        line = fallback_line("hairgi", rep["verify"])
        if line:
            print(line, file=sys.stderr)
        print(summary_line(rep["verify"]))
    if args.report:
        print(f"hairgi: report {args.report}")
    return 0


def _add_stitch_args(p):
    p.add_argument("out", help="merged layer, .usda or .usdc/.usd (written atomically)")
    p.add_argument("chunks", nargs="+", metavar="CHUNK", help="layers written by hairgi bake --frames ..., in any order")
    p.add_argument("--frames", help="A:B[:step] or f1,f2,...: the chunks together must hold exactly these frames")
    p.add_argument("--chunk-report", action="append", default=[], metavar="JSON",
                   help="a chunk's run report (hairgi bake --report); repeatable, one per chunk")
    p.add_argument("--report", help="merge the --chunk-report files into one run report here (written atomically)")
    return p


def _cmd_stitch(args):
    from .stitch import stitch

    result = stitch(args.out, args.chunks, frames=args.frames, chunk_reports=args.chunk_report, report=args.report)
    print(f"hairgi: wrote {result.out_path} ({len(result.frames)} frame(s) from {len(result.chunks)} chunk(s), "
          f"{result.seconds:.2f} s)")
    if args.report:
        print(f"hairgi: report {args.report}")
    return 0


def build_parser():
    parser = argparse.ArgumentParser(prog="hairgi", description="Point-based ambient occlusion and colour bleeding for hair in USD scenes.")
    parser.add_argument("--version", action="version", version=f"hairgi {_core.__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_bake_args(sub.add_parser("bake", help="bake hair points with ao / indirect into a USD layer"))
    sub.add_parser("verify", add_help=False,
                   help="compare a bake's ao with Embree ray-traced ground truth (hairgi verify --help)")
    _add_stitch_args(sub.add_parser("stitch", help="merge layers baked from chunks of a shot's frames into one layer"))
    return parser


def _raise_interrupted(signum, frame):
    raise Interrupted(signum)


def _interrupt_again_when_swallowed(hook):
    """A ``sys.unraisablehook`` for the run: an interrupt raised where Python
    cannot propagate it (the signal handler ran inside a callback, e.g. an
    import lock's clean-up during a first import in verify) is not printed as
    an ignored exception; the signal is sent again, to land at the next
    instruction of the run. Anything else goes to ``hook``."""

    def unraisable(info):
        if isinstance(info.exc_value, Interrupted):
            os.kill(os.getpid(), info.exc_value.signum)
            return
        hook(info)

    return unraisable


def main(argv=None) -> int:
    as_program = argv is None  # the console script or ``python -m hairgi``
    argv = sys.argv[1:] if argv is None else list(argv)
    # SIGINT and SIGTERM unwind the run as an exception, so that every
    # temporary file is removed on the way out; exit 128 + the signal number.
    handlers = {}
    unraisable = sys.unraisablehook
    if threading.current_thread() is threading.main_thread():
        for signum in (signal.SIGINT, signal.SIGTERM):
            handlers[signum] = signal.signal(signum, _raise_interrupted)
        sys.unraisablehook = _interrupt_again_when_swallowed(unraisable)
    try:
        return _main(argv)
    except Exception as exc:
        # The signal handler ran while a C++ call (usd-core's Boost.Python)
        # was returning: it wraps the interrupt as the cause of a
        # SystemError ("returned a result with an exception set"). It is
        # the interrupt all the same, and has unwound the same way.
        interrupt = _interrupt_within(exc)
        if interrupt is None:
            raise
        return _interrupted(interrupt.signum, as_program)
    except KeyboardInterrupt as exc:
        return _interrupted(getattr(exc, "signum", signal.SIGINT), as_program)
    finally:
        for signum, handler in handlers.items():
            signal.signal(signum, handler)
        sys.unraisablehook = unraisable


def _interrupt_within(exc):
    """The ``Interrupted`` among ``exc``'s causes and contexts, if any."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, Interrupted):
            return exc
        seen.add(id(exc))
        exc = exc.__cause__ if exc.__cause__ is not None else exc.__context__
    return None


def _interrupted(signum, as_program):
    """What an interrupted run does: says so, and exits (or returns) 128 +
    the signal number."""
    print(f"hairgi: interrupted ({signal.Signals(signum).name}); nothing written", file=sys.stderr)
    if as_program:
        # Leave without finalising the interpreter: the interrupted frame
        # may still run in the core (its result is not wanted, see
        # run._in_worker), and a thread coming back into a finalised
        # interpreter aborts the process. Every temporary file was
        # removed as the interrupt unwound.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(128 + int(signum))
    return 128 + int(signum)


def _main(argv):
    if argv[:1] == ["verify"]:
        from .verify import main as verify_main

        return verify_main(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command == "bake":
            return _cmd_bake(args)
        if args.command == "stitch":
            return _cmd_stitch(args)
    except StrictError as exc:
        print(f"hairgi: error: {exc}", file=sys.stderr)
        return 1
    except HairGIError as exc:
        print(f"hairgi: error: {exc}", file=sys.stderr)
        return 2
    parser.error(f"unknown command {args.command}")
    return 2
