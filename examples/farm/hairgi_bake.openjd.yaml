# Bakes a shot with hairgi on a render farm: one task per chunk of frames, each
# writing its own layer, then one task that stitches them into the shot's layer.
# Open Job Description 2023-09 with the TASK_CHUNKING extension (docs/farm.md).
#
#   openjd check examples/farm/hairgi_bake.openjd.yaml
#   openjd run examples/farm/hairgi_bake.openjd.yaml --step Stitch --run-dependencies \
#     -p Scene=/shots/sh010/groom.usd -p OutDir=/shots/sh010/hairgi -p Frames=1001-1100 -p ChunkSize=10
specificationVersion: jobtemplate-2023-09
extensions:
  - TASK_CHUNKING
name: "hairgi bake {{RawParam.Scene}} frames {{Param.Frames}}"
parameterDefinitions:
  - name: Scene
    type: PATH
    objectType: FILE
    dataFlow: IN
    description: The shot's USD file (only read).
  - name: OutDir
    type: PATH
    objectType: DIRECTORY
    dataFlow: OUT
    description: >-
      Folder of the result: OutDir/OutName, and the chunk layers in OutDir/chunks
      (kept: a failed stitch can be rerun without baking again).
  - name: OutName
    type: STRING
    default: hairgi.usdc
    description: File name of the stitched layer (.usda, .usdc or .usd).
  - name: Frames
    type: STRING
    default: "1-100"
    description: >-
      Integer frames as an OpenJD range expression (1001-1100, 1-99:2, 1,5,9-12).
      With no --reference-frame in BakeArgs, sample positions are fixed at the
      stage's startTimeCode, so every chunk agrees.
  - name: ChunkSize
    type: INT
    default: 10
    minValue: 1
    maxValue: 150
    description: Frames per task.
  - name: BakeArgs
    type: STRING
    default: ""
    description: >-
      More hairgi bake options, split like a shell would (e.g. "--hair /World/Hair
      --curve-fraction 0.2"). Not --out, --frames or --report: the job sets those.
  - name: Python
    type: STRING
    default: python3
    description: The Python interpreter that has hairgi installed (e.g. /opt/hairgi/.venv/bin/python).
steps:
  - name: Bake
    parameterSpace:
      taskParameterDefinitions:
        - name: Frame
          type: CHUNK[INT]
          range: "{{Param.Frames}}"
          chunks:
            defaultTaskCount: "{{Param.ChunkSize}}"
            rangeConstraint: NONCONTIGUOUS
    script:
      embeddedFiles:
        - name: bake
          type: TEXT
          filename: hairgi_bake_chunk.py
          data: |
            # Bakes one chunk: argv = scene, outdir, chunk range expression, bake args.
            import os, shlex, subprocess, sys

            def frames(expr):
                """The frames of an OpenJD integer range expression: 1-10, 1-9:2, -3--1, 1,5,9-12."""
                out = []
                for item in expr.replace(" ", "").split(","):
                    step = 1
                    if ":" in item:
                        item, step = item.split(":")
                        step = int(step)
                    head, sep, tail = item[1:].partition("-")
                    a = int(item[0] + head)
                    b = int(tail) if sep else a
                    out.extend(range(a, b + 1, step))
                return sorted(set(out))

            # ---- main
            scene, outdir, expr, extra = sys.argv[1:5]
            todo = frames(expr)
            chunks = os.path.join(outdir, "chunks")
            os.makedirs(chunks, exist_ok=True)
            name = "frames_%d_%d" % (todo[0], todo[-1])
            out = os.path.join(chunks, name + ".usdc")
            cmd = [sys.executable, "-m", "hairgi", "bake", scene, "--out", out,
                   "--report", os.path.join(chunks, name + ".report.json"),
                   "--frames=" + ",".join(str(f) for f in todo), "--no-progress"] + shlex.split(extra)
            print("hairgi chunk %s: %s" % (expr, " ".join(shlex.quote(c) for c in cmd)), flush=True)
            sys.exit(subprocess.call(cmd))
      actions:
        onRun:
          command: "{{Param.Python}}"
          args: ["{{Task.File.bake}}", "{{Param.Scene}}", "{{Param.OutDir}}", "{{Task.Param.Frame}}", "{{Param.BakeArgs}}"]
  - name: Stitch
    dependencies:
      - dependsOn: Bake
    script:
      embeddedFiles:
        - name: stitch
          type: TEXT
          filename: hairgi_stitch.py
          data: |
            # Stitches every chunk layer and merges their reports; --frames makes a missing,
            # stale or extra chunk an error.
            import glob, os, subprocess, sys

            def frames(expr):
                """The frames of an OpenJD integer range expression: 1-10, 1-9:2, -3--1, 1,5,9-12."""
                out = []
                for item in expr.replace(" ", "").split(","):
                    step = 1
                    if ":" in item:
                        item, step = item.split(":")
                        step = int(step)
                    head, sep, tail = item[1:].partition("-")
                    a = int(item[0] + head)
                    b = int(tail) if sep else a
                    out.extend(range(a, b + 1, step))
                return sorted(set(out))

            # ---- main
            outdir, outname, expr = sys.argv[1:4]
            chunks = sorted(glob.glob(os.path.join(outdir, "chunks", "frames_*.usdc")))
            out = os.path.join(outdir, outname)
            cmd = [sys.executable, "-m", "hairgi", "stitch", out] + chunks
            # The chunks' run reports, merged into one beside the result.
            for c in chunks:
                cmd += ["--chunk-report", os.path.splitext(c)[0] + ".report.json"]
            cmd += ["--report", out + ".report.json"]
            cmd += ["--frames=" + ",".join(str(f) for f in frames(expr))]  # "=": frames may be negative
            print("hairgi stitch: %d chunk(s)" % len(chunks), flush=True)
            sys.exit(subprocess.call(cmd))
      actions:
        onRun:
          command: "{{Param.Python}}"
          args: ["{{Task.File.stitch}}", "{{Param.OutDir}}", "{{Param.OutName}}", "{{Param.Frames}}"]
