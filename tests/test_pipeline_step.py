"""examples/pipeline_step.py: the Python API on a live stage, published as a shot layer."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from pxr import Sdf, Usd

from conftest import ROOT, run_cli

STEP = ROOT / "examples" / "pipeline_step.py"
# Cheap settings (GI still runs); SAME_FLAGS say the same on the command line.
PARAMS = {"bake": {"curve_fraction": 0.05}, "gi": {"resolution": 4, "light_samples": 2, "max_solid_angle": 0.5, "mesh_spacing": 3.0}}
SAME_FLAGS = ["--curve-fraction", "0.05", "--microbuffer", "4", "--light-samples", "2", "--max-solid-angle", "0.5",
              "--mesh-spacing", "3"]
HAIR_POINTS = "/HairGI/World/Character/Hair"


def _step(*args):
    return subprocess.run([sys.executable, str(STEP), *map(str, args)], capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def published(groom, tmp_path_factory):
    out_dir = tmp_path_factory.mktemp("pipeline")
    before = groom.read_bytes()
    proc = _step(groom, "--out", out_dir / "shot.usda", "--frames", "1:2", "--params", json.dumps(PARAMS))
    assert proc.returncode == 0, proc.stderr
    assert groom.read_bytes() == before, "the step changed its input"
    return out_dir, proc


def test_saved_shot_composes_ao_on_the_hair_points(groom, published):
    out_dir, proc = published
    shot = Sdf.Layer.OpenAsAnonymous(str(out_dir / "shot.usda"))
    # The GI layer is the strongest sublayer, over the input; both relative to the shot layer.
    assert list(shot.subLayerPaths) == ["shot.hairgi.usdc", os.path.relpath(groom, out_dir)]
    gi = Sdf.Layer.OpenAsAnonymous(str(out_dir / "shot.hairgi.usdc"))
    assert list(gi.subLayerPaths) == []  # the input is composed once, by the shot layer

    stage = Usd.Stage.Open(str(out_dir / "shot.usda"))
    assert stage.GetStartTimeCode() == 1 and stage.GetEndTimeCode() == 3
    assert stage.GetPrimAtPath("/World/Character/Hair").GetTypeName() == "BasisCurves"  # the input, composed
    points = stage.GetPrimAtPath(HAIR_POINTS)
    assert points.GetTypeName() == "Points"
    ao = points.GetAttribute("primvars:ao")
    assert ao.GetTimeSamples() == [1.0, 2.0]
    for t in (1.0, 2.0):
        values = np.asarray(ao.Get(t))
        n = len(points.GetAttribute("points").Get(t))
        assert len(values) == n > 100
        assert values.min() >= 0.0 and values.max() <= 1.0 and values.max() > values.min()
    head_ao = stage.GetPrimAtPath("/World/Character/Head").GetAttribute("primvars:ao")
    assert head_ao and head_ao.GetTimeSamples() == [1.0, 2.0]  # the GI layer's over on the mesh composes too
    assert "the live stage composes ao on 1 prim(s)" in proc.stdout


def test_published_values_are_those_of_hairgi_bake(groom, published, tmp_path):
    """The live-stage API run and the command line give the same points and ao."""
    out_dir, _ = published
    run_cli("bake", groom, "--out", tmp_path / "cli.usdc", "--frames", "1:2", "--no-progress", *SAME_FLAGS, check=0)
    cli = Sdf.Layer.OpenAsAnonymous(str(tmp_path / "cli.usdc"))
    gi = Sdf.Layer.OpenAsAnonymous(str(out_dir / "shot.hairgi.usdc"))
    for attr in ("points", "primvars:ao", "primvars:indirect", "primvars:hairgi:curveIndex"):
        path = f"{HAIR_POINTS}.{attr}"
        for t in (1.0, 2.0):
            assert np.array_equal(np.asarray(gi.QueryTimeSample(path, t)), np.asarray(cli.QueryTimeSample(path, t))), (attr, t)


def test_step_errors_write_nothing(groom, fixtures_dir, tmp_path):
    proc = _step(tmp_path / "nope.usda", "--out", tmp_path / "shot.usda")
    assert proc.returncode == 2 and "nope.usda: no such file" in proc.stderr
    proc = _step(groom, "--out", tmp_path / "shot.usda", "--params", json.dumps({"gi": {"no_such_key": 1}}))
    assert proc.returncode == 2 and "parameters" in proc.stderr, proc.stderr
    proc = _step(fixtures_dir / "bad_inputs.usda", "--out", tmp_path / "shot.usda", "--strict")
    assert proc.returncode == 1 and "--strict" in proc.stderr, proc.stderr
    assert os.listdir(tmp_path) == []
