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


def _two_curve_prims(path, bad):
    """/World/Good and /World/Bad, two cubic B-spline prims of 4 curves; ``bad``
    sets one of /World/Bad's tokens to a value USD lets one author."""
    from pxr import Sdf, Usd, UsdGeom, Vt
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.Xform.Define(stage, "/World")
    for name in ("Good", "Bad"):
        c = UsdGeom.BasisCurves.Define(stage, f"/World/{name}")
        c.CreateTypeAttr("cubic")
        c.CreateBasisAttr("bspline")
        c.CreateCurveVertexCountsAttr(Vt.IntArray([6] * 4))
        x0 = 0.0 if name == "Good" else 3.0
        pts = [(x0 + 0.2 * i, 0.1 * k, 0.0) for i in range(4) for k in range(6)]
        c.CreatePointsAttr(Vt.Vec3fArray(pts))
        c.CreateWidthsAttr(Vt.FloatArray([0.01] * 24))
        c.SetWidthsInterpolation("vertex")
    bad(stage.GetPrimAtPath("/World/Bad"))
    stage.GetRootLayer().Save()


def _bogus_basis(prim):
    prim.GetAttribute("basis").Set("bogus")


def _bogus_widths_interpolation(prim):
    prim.GetAttribute("widths").SetMetadata("interpolation", "bogus")


def test_bad_tokens_skip_the_prim_with_a_warning(tmp_path):
    """A BasisCurves prim with basis "bogus" or widths interpolation "bogus" is skipped
    with a warning naming the prim, the attribute and the value (exit 0; 1 with
    --strict, nothing written); the other prim is baked as it is alone."""
    import numpy as np
    from pxr import Usd

    def good_arrays(out):
        stage = Usd.Stage.Open(str(out))
        prim = stage.GetPrimAtPath("/HairGI/World/Good")
        return {a.GetName(): np.asarray(a.Get()) for a in prim.GetAttributes() if a.GetTypeName().isArray and a.Get() is not None}

    alone_src = tmp_path / "alone.usda"
    _two_curve_prims(alone_src, lambda prim: prim.GetStage().RemovePrim(prim.GetPath()))
    alone, _, _ = bake_cli(alone_src, tmp_path, "--curve-fraction", "1", name="alone_out.usda")
    want = good_arrays(alone)
    assert "points" in want and "primvars:ao" in want, sorted(want)
    for bad, attribute in ((_bogus_basis, "basis"), (_bogus_widths_interpolation, "widths")):
        src = tmp_path / f"{bad.__name__}.usda"
        _two_curve_prims(src, bad)
        out, rep, proc = bake_cli(src, tmp_path, "--curve-fraction", "1", name=f"{bad.__name__}_out.usda")
        warned = [w for f in [rep["plan"]] + rep["frame_reports"] for w in f.get("warnings", []) if w.get("prim") == "/World/Bad"]
        warned += [w for w in rep.get("warnings", []) if w.get("prim") == "/World/Bad"]
        assert warned and warned[0]["attribute"] == attribute and "'bogus'" in warned[0]["message"], (rep.get("warnings"), warned)
        assert "Traceback" not in proc.stderr
        from pxr import Usd, UsdGeom
        stage = Usd.Stage.Open(str(out))
        assert stage.GetPrimAtPath("/HairGI/World/Good").IsValid()
        assert not stage.GetPrimAtPath("/HairGI/World/Bad").IsValid()
        assert len(UsdGeom.Points(stage.GetPrimAtPath("/HairGI/World/Good")).GetPointsAttr().Get(Usd.TimeCode.Default()) or []) > 0
        got = good_arrays(out)
        assert sorted(got) == sorted(want) and all(np.array_equal(got[k], want[k]) for k in want), attribute
        strict_out = tmp_path / f"{bad.__name__}_strict.usda"
        proc = run_cli("bake", src, "--out", strict_out, "--strict", "--no-progress", check=1)
        assert "/World/Bad" in proc.stderr and "Traceback" not in proc.stderr
        assert not strict_out.exists()


def test_bogus_basis_on_linear_curves_is_ignored(tmp_path):
    """USD ignores the basis of linear curves, so a bogus token there changes nothing:
    both prims are baked, as they would be with a valid basis."""
    def linear_bogus(prim):
        prim.GetAttribute("type").Set("linear")
        prim.GetAttribute("basis").Set("bogus")

    def linear_valid(prim):
        prim.GetAttribute("type").Set("linear")

    counts = []
    for bad in (linear_bogus, linear_valid):
        src = tmp_path / f"{bad.__name__}.usda"
        _two_curve_prims(src, bad)
        out, rep, proc = bake_cli(src, tmp_path, "--curve-fraction", "1", "--no-gi", name=f"{bad.__name__}_out.usda")
        assert "Traceback" not in proc.stderr
        from pxr import Usd, UsdGeom
        stage = Usd.Stage.Open(str(out))
        counts.append(len(UsdGeom.Points(stage.GetPrimAtPath("/HairGI/World/Bad")).GetPointsAttr().Get(Usd.TimeCode.Default()) or []))
    assert counts[0] == counts[1] > 0, counts
