"""Bad input: a clear message naming file, prim and attribute, a non-zero exit,
and nothing lost (input untouched, no half-written output)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from conftest import bake_cli, run_cli


def _digest(path):
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _leftovers(folder):
    return sorted(p.name for p in Path(folder).iterdir() if ".tmp-" in p.name)


def test_missing_file(tmp_path):
    proc = run_cli("bake", tmp_path / "nope.usda", "--out", tmp_path / "o.usda", check=2)
    assert "nope.usda" in proc.stderr and "no such file" in proc.stderr
    assert not (tmp_path / "o.usda").exists()


def test_not_a_usd_file(tmp_path):
    src = tmp_path / "garbage.usda"
    src.write_text("this is not USD\n")
    proc = run_cli("bake", src, "--out", tmp_path / "o.usda", check=2)
    assert "garbage.usda" in proc.stderr and "not a USD file" in proc.stderr
    assert not (tmp_path / "o.usda").exists()
    assert _leftovers(tmp_path) == []


def test_path_that_names_no_prim(fixtures_dir, tmp_path):
    proc = run_cli("bake", fixtures_dir / "single_curve.usda", "--out", tmp_path / "o.usda", "--hair", "/No/Such/Prim", check=2)
    assert "/No/Such/Prim" in proc.stderr and "names no prim" in proc.stderr
    assert "single_curve.usda" in proc.stderr
    assert not (tmp_path / "o.usda").exists()


def test_bad_prims_are_skipped_and_reported_by_name(fixtures_dir, tmp_path):
    src = fixtures_dir / "bad_inputs.usda"
    before = _digest(src)
    out, rep, _ = bake_cli(src, tmp_path)
    assert _digest(src) == before, "the input was modified"
    frame = rep["frame_reports"][0]
    skipped = {p["prim"]: p for p in frame["skipped_prims"]}
    assert "/Bad/CountsSumMismatch" in skipped
    assert skipped["/Bad/CountsSumMismatch"]["attribute"] == "curveVertexCounts"
    warnings = frame["warnings"]
    widths = [w for w in warnings if w["prim"] == "/Bad/WidthsWrongLength"]
    assert widths and widths[0]["attribute"] == "widths", warnings
    nan = sorted(w["curve"] for w in warnings if w["prim"] == "/Bad/NaNCV" and w.get("curve") is not None)
    read = {p["prim"]: p for p in frame["hair_prims"]}
    assert read["/Bad/NaNCV"]["curves"] == 3 and read["/Bad/NaNCV"]["valid_curves"] == 1
    assert len(nan) == 2
    assert read["/Bad/TooFewCVs"]["valid_curves"] == 1
    # A negative count owns no CVs, so [6, -2, 4] claims 10 CVs of 8: the prim is unusable.
    assert skipped["/Bad/NegativeCount"]["attribute"] == "curveVertexCounts"
    assert "/Bad/NegativeCount" not in read


def test_named_bad_prim_is_an_error_and_writes_nothing(fixtures_dir, tmp_path):
    out = tmp_path / "o.usda"
    proc = run_cli("bake", fixtures_dir / "bad_inputs.usda", "--out", out, "--hair", "/Bad/CountsSumMismatch", check=2)
    assert "/Bad/CountsSumMismatch" in proc.stderr and "curveVertexCounts" in proc.stderr
    assert "bad_inputs.usda" in proc.stderr
    assert not out.exists() and _leftovers(tmp_path) == []


def test_strict_fails_and_writes_nothing(fixtures_dir, tmp_path):
    out = tmp_path / "o.usda"
    report = tmp_path / "r.json"
    proc = run_cli("bake", fixtures_dir / "bad_inputs.usda", "--out", out, "--report", report, "--strict", check=1)
    assert "--strict" in proc.stderr and "/Bad/" in proc.stderr
    assert not out.exists() and not report.exists()


def test_nan_cvs_never_reach_the_output(fixtures_dir, tmp_path):
    from pxr import Usd

    out, rep, _ = bake_cli(fixtures_dir / "bad_inputs.usda", tmp_path)
    stage = Usd.Stage.Open(str(out))
    prim = stage.GetPrimAtPath("/HairGI/Bad/NaNCV")
    assert prim, "the valid curve of /Bad/NaNCV must still be baked"
    import numpy as np

    for attr in prim.GetAttributes():
        for t in attr.GetTimeSamples() or [Usd.TimeCode.Default()]:
            value = attr.Get(t)
            if value is not None and hasattr(value, "__len__") and len(value) and not isinstance(value, str):
                arr = np.asarray(value)
                if arr.dtype.kind == "f":
                    assert np.isfinite(arr).all(), attr.GetName()


def test_output_onto_input_is_refused(fixtures_dir, tmp_path):
    src = tmp_path / "scene.usda"
    src.write_bytes((fixtures_dir / "single_curve.usda").read_bytes())
    before = _digest(src)
    proc = run_cli("bake", src, "--out", src, check=2)
    assert "never overwrites its input" in proc.stderr
    assert _digest(src) == before


def test_bad_parameters_are_named(fixtures_dir, tmp_path):
    proc = run_cli("bake", fixtures_dir / "single_curve.usda", "--out", tmp_path / "o.usda",
                   "--params", json.dumps({"bake": {"curve_fractoin": 0.2}}), check=2)
    assert "curve_fractoin" in proc.stderr
    proc = run_cli("bake", fixtures_dir / "single_curve.usda", "--out", tmp_path / "o.usda", "--frames", "5:1", check=2)
    assert "--frames" in proc.stderr
    assert not (tmp_path / "o.usda").exists()


def test_existing_output_survives_a_failed_run(fixtures_dir, tmp_path):
    out = tmp_path / "o.usda"
    out.write_text("#usda 1.0\n")
    before = _digest(out)
    run_cli("bake", fixtures_dir / "bad_inputs.usda", "--out", out, "--hair", "/Bad/CountsSumMismatch", check=2)
    assert _digest(out) == before
