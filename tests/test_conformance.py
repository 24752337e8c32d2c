"""Every file of OpenUSD's own test scenes goes through the tool, and its curves
are read as ``../shared/usd_conformance/manifest.json`` says they are."""

from __future__ import annotations

import json

import pytest

from conftest import CONFORMANCE, bake_cli

if not (CONFORMANCE / "manifest.json").exists():
    pytest.skip(f"no conformance set at {CONFORMANCE} (set HAIRGI_SHARED)", allow_module_level=True)

MANIFEST = {f["file"]: f for f in json.loads((CONFORMANCE / "manifest.json").read_text())["files"]}


@pytest.mark.parametrize("rel", sorted(MANIFEST))
def test_file_goes_through_and_curves_are_read(rel, tmp_path):
    entry = MANIFEST[rel]
    out, rep, _ = bake_cli(CONFORMANCE / rel, tmp_path)
    assert out.exists()
    frame = rep["frame_reports"][0]
    read = {p["prim"]: p for p in frame["hair_prims"]}
    skipped = {p["prim"]: p for p in frame["skipped_prims"]}
    warned_prims = {w["prim"]: w for w in frame["warnings"]}
    left_out = {p["prim"]: p["reason"] for p in rep["left_out"]}
    for curves in entry["basisCurves"]:
        path = curves["path"]
        inactive_root = next((p for p, why in left_out.items() if why.startswith("inactive") and (path + "/").startswith(p + "/")), None)
        if inactive_root is not None:
            assert path not in read  # deactivated in the file: a renderer leaves it out too
            continue
        if path in skipped:
            # Counts that do not add up to the points (negative counts own no
            # CVs), at the frame read: unusable, skipped by name.
            assert skipped[path]["attribute"] == "curveVertexCounts", skipped[path]
            assert (curves["sumCurveVertexCounts"] != curves["numPoints"] or curves["minMaxCount"][0] < 0
                    or curves["curveVertexCountsTimeSampled"]), skipped[path]
            assert path not in read
            continue
        if curves["basis"] not in ("bezier", "bspline", "catmullRom") and curves["type"] == "cubic":
            # Unknown basis (e.g. 'hermite'): the prim is left out and says why.
            assert path in warned_prims and "basis" in warned_prims[path]["message"], frame["warnings"]
            assert path not in read
            continue
        assert path in read, f"{path} not read; skipped: {skipped.get(path)}"
        got = read[path]
        if not curves["curveVertexCountsTimeSampled"]:
            assert got["curves"] == curves["numCurves"], path
            assert got["cvs"] == curves["numPoints"], path
            expected_invalid = sorted(curves["invalidCurveIndices(docRules)"])
            assert got["invalid_curves"] == expected_invalid, (path, frame["warnings"])
            for i in expected_invalid:  # each one is explained, by index
                assert any(w["prim"] == path and w.get("curve") == i for w in frame["warnings"]), (path, i)
            assert got["valid_curves"] == curves["numCurves"] - len(expected_invalid)


def test_every_file_is_covered():
    on_disk = sorted(str(p.relative_to(CONFORMANCE)) for p in CONFORMANCE.rglob("*.usd*"))
    assert on_disk == sorted(MANIFEST)
