"""A pipeline step that bakes hair GI on a live stage and publishes a shot layer.

    python examples/pipeline_step.py shot.usda --out shot_lit.usda [--frames 1001:1010] [--params JSON]

1. opens the shot stage (the file is only read);
2. calls the Python API, ``hairgi.bake(stage, None, ...)``: nothing is written,
   the result is an anonymous ``Sdf.Layer`` in memory;
3. inserts that layer into the stage's session layer, so the live stage (a DCC
   session, a later step of the same process) composes the hair points with
   ``ao``/``indirect`` at once;
4. saves the result: the GI layer beside ``--out`` (``<out>.hairgi.usdc``) and
   the shot layer ``--out``, which sublayers the GI layer (strongest) over the
   input. Each file is written to a temporary name and renamed, so a reader
   never sees half a file, and an error in the bake writes nothing.

Exit codes as ``hairgi bake``: 0 success, 1 ``--strict`` found problems, 2 an error.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from pxr import Sdf, Usd, UsdGeom

import hairgi
from hairgi.usd_io import save_layer_atomic


def shot_layer(stage, gi_path, input_path, out_path):
    """A new shot layer: the GI layer over the input, with the input's stage metadata."""
    layer = Sdf.Layer.CreateAnonymous(".usda")
    out_dir = os.path.dirname(os.path.abspath(out_path))
    layer.subLayerPaths.append(os.path.relpath(gi_path, out_dir))
    layer.subLayerPaths.append(os.path.relpath(os.path.abspath(input_path), out_dir))
    root = stage.GetRootLayer()
    for key in ("startTimeCode", "endTimeCode", "framesPerSecond", "timeCodesPerSecond"):
        if root.pseudoRoot.HasInfo(key):
            layer.pseudoRoot.SetInfo(key, root.pseudoRoot.GetInfo(key))
    layer.pseudoRoot.SetInfo("upAxis", UsdGeom.GetStageUpAxis(stage))
    layer.pseudoRoot.SetInfo("metersPerUnit", UsdGeom.GetStageMetersPerUnit(stage))
    default_prim = stage.GetDefaultPrim()
    if default_prim:
        layer.defaultPrim = default_prim.GetName()
    return layer


def run(input_path, out_path, frames=None, params=None, strict=False):
    if os.path.splitext(out_path)[1].lower() not in (".usda", ".usdc", ".usd"):
        raise hairgi.InputError(f"--out {out_path}: the shot layer must end in .usda, .usdc or .usd")
    if not os.path.isdir(os.path.dirname(os.path.abspath(out_path))):
        raise hairgi.InputError(f"--out {out_path}: folder {os.path.dirname(os.path.abspath(out_path))} does not exist")
    if not os.path.isfile(input_path):
        raise hairgi.InputError(f"{input_path}: no such file")
    if os.path.exists(out_path) and os.path.samefile(out_path, input_path):
        raise hairgi.InputError(f"--out {out_path}: is the input; the step never overwrites it")
    stage = Usd.Stage.Open(input_path)
    if stage is None:
        raise hairgi.InputError(f"{input_path}: not a USD file that usd-core can open")

    result = hairgi.bake(stage, None, frames=frames, params=params, strict=strict, progress=False)
    gi = result.layer
    # The GI layer sublayers the stage's root layer; in this stack the root is already
    # there (and in the shot layer it is its own sublayer): drop it, do not compose it twice.
    gi.subLayerPaths.clear()

    # Live: the session layer is the strongest layer of the stage.
    stage.GetSessionLayer().subLayerPaths.insert(0, gi.identifier)

    gi_path = os.path.splitext(os.path.abspath(out_path))[0] + ".hairgi.usdc"
    save_layer_atomic(gi, gi_path)
    save_layer_atomic(shot_layer(stage, gi_path, input_path, out_path), out_path)
    n_points = sum(h["n_out"] for f in result.report["frame_reports"] for h in f["stages"] if h["stage"] == "write")
    return stage, result, gi_path, n_points


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("input", help="the shot's USD file (only read)")
    p.add_argument("--out", required=True, help="the shot layer to write (.usda, .usdc or .usd); the GI layer goes beside it")
    p.add_argument("--frames", help="A:B[:step] or f1,f2,... (default: the stage's start..end)")
    p.add_argument("--params", help="hairgi core parameters as JSON (schemas/params.schema.json)")
    p.add_argument("--strict", action="store_true", help="fail (exit 1, write nothing) if anything in the input had to be skipped")
    args = p.parse_args(argv)
    try:
        params = json.loads(args.params) if args.params else None
        stage, result, gi_path, n_points = run(args.input, args.out, args.frames, params, args.strict)
    except json.JSONDecodeError as exc:
        print(f"pipeline_step: error: --params: {exc}", file=sys.stderr)
        return 2
    except hairgi.StrictError as exc:
        print(f"pipeline_step: error: {exc}", file=sys.stderr)
        return 1
    except hairgi.HairGIError as exc:
        print(f"pipeline_step: error: {exc}", file=sys.stderr)
        return 2
    live = [p for p in stage.Traverse() if p.GetPath().HasPrefix("/HairGI") and p.GetAttribute("primvars:ao")]
    print(f"pipeline_step: {len(result.report['frames'])} frame(s), {n_points} points written in all; "
          f"the live stage composes ao on {len(live)} prim(s)")
    print(f"pipeline_step: wrote {gi_path} and {os.path.abspath(args.out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
