"""Farm splitting: the OpenJD template run locally, task by task, and ``hairgi stitch``.

The stitched layer of a chunked bake must be the layer a single-process bake of
the same frames writes: every spec, every field, every time sample and value.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import openjd.model as openjd_model
import pytest
import yaml
from jsonschema import Draft202012Validator
from pxr import Sdf
from referencing import Registry, Resource

from conftest import ROOT, run_cli

TEMPLATE = ROOT / "examples" / "farm" / "hairgi_bake.openjd.yaml"
# Cheap settings so that the test runs in seconds; GI still runs (ao on every point).
FAST = ["--curve-fraction", "0.05", "--microbuffer", "4", "--light-samples", "2", "--max-solid-angle", "0.5",
        "--mesh-spacing", "3"]


def _openjd(*args):
    exe = Path(sys.executable).parent / "openjd"
    assert exe.exists(), f"{exe}: openjd-cli is not installed (requirements.txt pins it)"
    proc = subprocess.run([str(exe), *map(str, args)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, f"openjd {' '.join(map(str, args))}: exit {proc.returncode}\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}"
    return proc


def _norm(value):
    """A field value as plain Python, so that arrays compare element by element and exactly."""
    if isinstance(value, dict):
        return {k: _norm(v) for k, v in value.items()}
    if type(value).__module__.startswith("pxr") and hasattr(value, "__len__"):
        return np.asarray(value).tolist()
    return value


def layer_content(path):
    """Every spec of a layer: ``{spec path: {field: value}}``, time samples included.

    Sublayers are left out here (they are relative to each layer's folder) and
    compared resolved, by the caller."""
    layer = Sdf.Layer.OpenAsAnonymous(str(path))
    paths = []
    layer.Traverse(Sdf.Path.absoluteRootPath, paths.append)
    content = {}
    for p in paths:
        spec = layer.GetObjectAtPath(p)
        content[str(p)] = {k: _norm(spec.GetInfo(k)) for k in spec.ListInfoKeys() if k not in ("subLayers", "subLayerOffsets")}
    return content, layer


def assert_same_layer(a, b):
    ca, la = layer_content(a)
    cb, lb = layer_content(b)
    assert sorted(ca) == sorted(cb), f"specs differ: {sorted(set(ca) ^ set(cb))[:10]}"
    for p in ca:
        assert ca[p].keys() == cb[p].keys(), f"{p}: fields differ: {set(ca[p]) ^ set(cb[p])}"
        for k in ca[p]:
            assert ca[p][k] == cb[p][k], f"{p}: field {k} differs between {a} and {b}"
    resolve = lambda layer, path: [os.path.normpath(os.path.join(os.path.dirname(path), s)) for s in layer.subLayerPaths]
    assert resolve(la, a) == resolve(lb, b)
    return ca


@pytest.fixture(scope="module")
def farm(groom, tmp_path_factory):
    """A single-process bake and the OpenJD job run task by task (chunks 1-2 and 3-3, then the stitch)."""
    base = tmp_path_factory.mktemp("farm")
    single = base / "single"
    single.mkdir()
    run_cli("bake", groom, "--out", single / "hairgi.usdc", "--report", single / "hairgi.usdc.report.json", "--no-progress",
            *FAST, check=0)
    outdir = base / "job"
    params = ["-p", f"Scene={groom}", "-p", f"OutDir={outdir}", "-p", "Frames=1-3", "-p", "ChunkSize=2",
              "-p", f"Python={sys.executable}", "-p", "BakeArgs=" + " ".join(FAST)]
    # Each task on its own, as a farm's workers would run them, then the stitch alone.
    for chunk in ("3-3", "1-2"):
        _openjd("run", TEMPLATE, "--step", "Bake", "--task-param", f"Frame={chunk}", *params)
    _openjd("run", TEMPLATE, "--step", "Stitch", "--no-run-dependencies", *params)
    return {"groom": groom, "single": single / "hairgi.usdc", "outdir": outdir, "stitched": outdir / "hairgi.usdc",
            "chunks": outdir / "chunks", "base": base}


def test_template_passes_openjd_check():
    proc = _openjd("check", TEMPLATE)
    assert "passes validation" in proc.stdout


def _embedded(step):
    """The embedded script of a step, and its frame parser (the code before '# ---- main')."""
    template = yaml.safe_load(TEMPLATE.read_text())
    text = next(s for s in template["steps"] if s["name"] == step)["script"]["embeddedFiles"][0]["data"]
    scope = {}
    exec(compile(text.split("# ---- main")[0], f"{TEMPLATE}:{step}", "exec"), scope)
    return template, scope["frames"]


@pytest.mark.parametrize("frames,size", [("1-25", 10), ("1001-1100", 7), ("1-9:2", 2), ("-3-4", 3), ("1,5,9-12", 2)])
def test_template_chunks_cover_the_frames_once(groom, tmp_path, frames, size):
    """OpenJD's own expansion of the Bake step: chunks of at most ChunkSize frames, each frame in one
    chunk, and the scripts' parser reads every chunk expression as OpenJD means it."""
    template, bake_frames = _embedded("Bake")
    _, stitch_frames = _embedded("Stitch")
    jt = openjd_model.decode_job_template(template=template, supported_extensions=["TASK_CHUNKING"])
    values = openjd_model.preprocess_job_parameters(
        job_template=jt, job_parameter_values={"Scene": str(groom), "OutDir": str(tmp_path), "Frames": frames, "ChunkSize": str(size)},
        job_template_dir=TEMPLATE.parent, current_working_dir=tmp_path)
    job = openjd_model.create_job(job_template=jt, job_parameter_values=values)
    bake = next(s for s in job.steps if s.name == "Bake")
    chunks = [task["Frame"].value for task in openjd_model.StepParameterSpaceIterator(space=bake.parameterSpace)]
    everything = sorted(openjd_model.IntRangeExpr.from_str(frames))
    assert len(chunks) == -(-len(everything) // size)  # one task per ChunkSize frames
    seen = []
    for c in chunks:
        mine = bake_frames(c)
        assert mine == sorted(openjd_model.IntRangeExpr.from_str(c)), c
        assert 1 <= len(mine) <= size, c
        seen.extend(mine)
    assert sorted(seen) == everything and len(set(seen)) == len(seen)
    assert stitch_frames(frames) == everything


def test_stitched_farm_run_equals_single_process_run(farm):
    content = assert_same_layer(farm["single"], farm["stitched"])
    stitched = Sdf.Layer.OpenAsAnonymous(str(farm["stitched"]))
    assert list(stitched.subLayerPaths) == [os.path.relpath(farm["groom"], farm["outdir"])]
    # Not trivially equal: three frames of points with ao, all different.
    samples = content["/HairGI/World/Character/Hair.primvars:ao"]["timeSamples"]
    assert sorted(samples) == [1.0, 2.0, 3.0]
    assert all(len(v) > 100 for v in samples.values())
    assert samples[1.0] != samples[3.0]


def test_stitch_step_merges_the_chunk_reports(farm):
    """The job's merged report is a valid run report whose frames, per-stage point counts and
    plan are those of the single run."""
    schemas = {n: json.loads((ROOT / "schemas" / n).read_text()) for n in ("report.schema.json", "params.schema.json")}
    registry = Registry().with_resources([(v["$id"], Resource.from_contents(v)) for v in schemas.values()])
    validator = Draft202012Validator(schemas["report.schema.json"], registry=registry)
    merged = json.loads((farm["outdir"] / "hairgi.usdc.report.json").read_text())
    single = json.loads((farm["single"].parent / "hairgi.usdc.report.json").read_text())
    assert [e.message for e in validator.iter_errors(merged)] == []
    assert merged["frames"] == single["frames"] == [1.0, 2.0, 3.0]
    assert merged["output"] == str(farm["stitched"])
    counts = lambda rep: [[(s["stage"], s["n_in"], s["n_out"]) for s in f["stages"]] for f in rep["frame_reports"]]
    assert counts(merged) == counts(single)
    assert merged["plan"]["n_points"] == single["plan"]["n_points"] and merged["plan"]["reference_frame"] == 1.0
    assert merged["params"] == single["params"]
    chunk_seconds = [json.loads((farm["chunks"] / f"{n}.report.json").read_text())["seconds"] for n in ("frames_1_2", "frames_3_3")]
    assert merged["seconds"] >= sum(chunk_seconds)


def test_stitch_refuses_a_report_of_another_chunk(farm, tmp_path):
    chunks = [farm["chunks"] / "frames_1_2.usdc", farm["chunks"] / "frames_3_3.usdc"]
    one = farm["chunks"] / "frames_1_2.report.json"
    _assert_refused(tmp_path, *chunks, "--chunk-report", one, "--report", tmp_path / "r.json",
                    words=["no report for chunk(s)", "frames_3_3.usdc"])
    _assert_refused(tmp_path, *chunks, "--chunk-report", one, "--chunk-report", farm["single"].parent / "hairgi.usdc.report.json",
                    words=["are not the frames of any chunk"])
    _assert_refused(tmp_path, *chunks, "--report", tmp_path / "r.json", words=["--chunk-report"])
    assert not (tmp_path / "r.json").exists()


def test_chunks_fix_samples_at_the_stage_start(farm):
    """The chunk holding frame 3 alone was planned at startTimeCode 1, like the single run."""
    chunk = Sdf.Layer.OpenAsAnonymous(str(farm["chunks"] / "frames_3_3.usdc"))
    prim = chunk.GetPrimAtPath("/HairGI/World/Character/Hair")
    assert prim.customData["hairgi"]["referenceFrame"] == 1.0
    assert sorted(chunk.ListAllTimeSamples()) == [3.0]
    single = Sdf.Layer.OpenAsAnonymous(str(farm["single"]))
    for attr in ("points", "primvars:hairgi:curveIndex", "primvars:hairgi:u", "primvars:ao"):
        path = f"/HairGI/World/Character/Hair.{attr}"
        assert np.array_equal(np.asarray(chunk.QueryTimeSample(path, 3.0)), np.asarray(single.QueryTimeSample(path, 3.0))), attr
    report = json.loads((farm["chunks"] / "frames_3_3.report.json").read_text())
    assert report["frames"] == [3.0] and report["plan"]["reference_frame"] == 1.0


def test_stitch_does_not_depend_on_chunk_order(farm, tmp_path):
    chunks = sorted(farm["chunks"].glob("frames_*.usdc"))
    run_cli("stitch", tmp_path / "a.usda", *chunks, check=0)
    run_cli("stitch", tmp_path / "b.usda", *reversed(chunks), check=0)
    assert (tmp_path / "a.usda").read_bytes() == (tmp_path / "b.usda").read_bytes()
    assert_same_layer(tmp_path / "a.usda", farm["single"])


# ---------------------------------------------------------------- stitch errors


# Chunks for the error cases, cheap: no filter, fade or GI (they are stitched with each other).
CHEAP = ["--curve-fraction", "0.05", "--no-filter", "--no-fade", "--no-gi"]


def _bake_chunk(farm, name, frames, *extra):
    out = farm["base"] / "extra" / name
    out.parent.mkdir(exist_ok=True)
    if not out.exists():
        run_cli("bake", farm["groom"], "--out", out, "--frames", frames, "--no-progress", *CHEAP, *extra, check=0)
    return out


def _assert_refused(tmp_path, *args, words):
    out = tmp_path / "stitched.usdc"
    proc = run_cli("stitch", out, *args, check=2)
    for w in words:
        assert w in proc.stderr, proc.stderr
    assert not out.exists()
    assert not [p for p in os.listdir(tmp_path) if ".tmp-" in p]
    return proc


def test_stitch_refuses_overlapping_chunks(farm, tmp_path):
    first = _bake_chunk(farm, "frames_1_2.usdc", "1:2")
    overlap = _bake_chunk(farm, "frames_2_3.usdc", "2:3")
    _assert_refused(tmp_path, first, overlap, words=["overlap", "frames_1_2.usdc", "frames_2_3.usdc", "frame(s) 2"])
    # The same two without the overlap stitch: the refusal is the overlap, nothing else.
    run_cli("stitch", tmp_path / "ok.usdc", first, _bake_chunk(farm, "frames_3_3.usdc", "3:3"), check=0)


def test_stitch_refuses_chunks_baked_with_other_parameters(farm, tmp_path):
    other = _bake_chunk(farm, "frames_3_3_other.usdc", "3:3", "--seed", "5")
    _assert_refused(tmp_path, _bake_chunk(farm, "frames_1_2.usdc", "1:2"), other, words=["hairgi:params differs", "frames_3_3_other.usdc"])


def test_stitch_refuses_chunks_baked_with_another_selection(farm, tmp_path):
    other = _bake_chunk(farm, "frames_3_3_res.usdc", "3:3", "--resolution", "320x240")
    _assert_refused(tmp_path, _bake_chunk(farm, "frames_1_2.usdc", "1:2"), other,
                    words=["hairgi:selection differs", "frames_3_3_res.usdc", "320, 240"])


def test_stitch_refuses_chunks_with_another_reference_frame(farm, tmp_path):
    other = _bake_chunk(farm, "frames_3_3_ref3.usdc", "3:3", "--reference-frame", "3")
    _assert_refused(tmp_path, _bake_chunk(farm, "frames_1_2.usdc", "1:2"), other, words=["hairgi:referenceFrame differs"])


def test_stitch_refuses_missing_or_extra_frames(farm, tmp_path):
    first = farm["chunks"] / "frames_1_2.usdc"
    _assert_refused(tmp_path, first, "--frames", "1:3", words=["no chunk holds frame(s) 3"])
    _assert_refused(tmp_path, first, "--frames", "1:1", words=["also hold frame(s) 2"])


def test_stitch_refuses_what_is_not_a_hairgi_chunk(farm, tmp_path):
    _assert_refused(tmp_path, farm["chunks"] / "frames_1_2.usdc", farm["groom"], words=[str(farm["groom"]), "not a layer written by hairgi bake"])
    _assert_refused(tmp_path, tmp_path / "nope.usdc", words=["nope.usdc: no such file"])


def test_stitch_never_overwrites_a_chunk(farm, tmp_path):
    chunk = farm["chunks"] / "frames_1_2.usdc"
    before = chunk.read_bytes()
    proc = run_cli("stitch", chunk, chunk, farm["chunks"] / "frames_3_3.usdc", check=2)
    assert "never overwrites" in proc.stderr
    assert chunk.read_bytes() == before


def test_stitch_python_api(farm, tmp_path):
    import hairgi

    result = hairgi.stitch(str(tmp_path / "api.usdc"), sorted(farm["chunks"].glob("frames_*.usdc"), reverse=True), frames="1:3")
    assert isinstance(result, hairgi.StitchResult)
    assert result.frames == [1.0, 2.0, 3.0]
    assert [Path(c).name for c in result.chunks] == ["frames_1_2.usdc", "frames_3_3.usdc"]
    assert_same_layer(tmp_path / "api.usdc", farm["single"])
    with pytest.raises(hairgi.InputError, match="overlap"):
        hairgi.stitch(str(tmp_path / "x.usdc"), [_bake_chunk(farm, "frames_1_2.usdc", "1:2"), _bake_chunk(farm, "frames_2_3.usdc", "2:3")])
    assert not (tmp_path / "x.usdc").exists()


def test_stitch_over_an_existing_output_with_a_missing_chunk(farm, tmp_path):
    out = tmp_path / "old.usdc"
    out.write_bytes(b"previous")
    proc = run_cli("stitch", out, farm["chunks"] / "frames_1_2.usdc", tmp_path / "gone.usdc", check=2)
    assert "gone.usdc: no such file" in proc.stderr
    assert out.read_bytes() == b"previous"  # untouched
