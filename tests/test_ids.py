"""Sample ids: ``ids`` (int64) on every output Points prim, one per baked sample.

An id is the sample's number in the bake plan, fixed at the reference frame, so
the same id names the same (curveIndex, u) on every frame and in every farm
chunk; the filter's per-frame subset shows as ids that come and go.
"""

from __future__ import annotations

import numpy as np
from pxr import Sdf, Usd, UsdGeom

from conftest import run_cli

# Cheap settings (as tests/test_farm.py): GI still runs, the filter thins per frame.
FAST = ["--curve-fraction", "0.05", "--microbuffer", "4", "--light-samples", "2", "--max-solid-angle", "0.5",
        "--mesh-spacing", "3"]


def _samples(path):
    """``{points prim: {time: (ids, curveIndex, u)}}`` of a baked layer."""
    stage = Usd.Stage.Open(str(path))
    out = {}
    for prim in stage.Traverse():
        if not prim.IsA(UsdGeom.Points):
            continue
        pts = UsdGeom.Points(prim)
        api = UsdGeom.PrimvarsAPI(prim)
        ids_attr = pts.GetIdsAttr()
        assert ids_attr.GetTypeName() == Sdf.ValueTypeNames.Int64Array
        frames = {}
        for t in pts.GetPointsAttr().GetTimeSamples():
            ids = np.asarray(ids_attr.Get(t), dtype=np.int64)
            curve = np.asarray(api.GetPrimvar("hairgi:curveIndex").Get(t))
            u = np.asarray(api.GetPrimvar("hairgi:u").Get(t), dtype=np.float32)
            assert len(ids) == len(curve) == len(u) == len(pts.GetPointsAttr().Get(t))
            frames[t] = (ids, curve, u)
        out[str(prim.GetPath())] = frames
    return out


def _identity_map(frames):
    """id -> (curveIndex, u bits) over every frame; asserts that no id names two samples."""
    seen = {}
    for t, (ids, curve, u) in frames.items():
        assert len(np.unique(ids)) == len(ids), f"frame {t}: an id is given twice"
        for i, c, b in zip(ids.tolist(), curve.tolist(), u.view(np.uint32).tolist()):
            assert seen.setdefault(i, (c, b)) == (c, b), f"frame {t}: id {i} names {(c, b)}, before {seen[i]}"
    return seen


def test_ids_name_the_same_sample_on_every_frame(groom, tmp_path):
    out = tmp_path / "gi.usdc"
    rep = tmp_path / "gi.json"
    run_cli("bake", groom, "--out", out, "--report", rep, "--no-progress", *FAST, check=0)
    samples = _samples(out)
    assert samples, "no Points prim written"
    import json

    n_planned = json.loads(rep.read_text())["plan"]["n_points"]
    for prim, frames in samples.items():
        assert sorted(frames) == [1.0, 2.0, 3.0]
        seen = _identity_map(frames)
        assert all(0 <= i < n_planned for i in seen)
        # The filter keeps a different subset on each frame: ids come and go.
        sets = [frozenset(ids.tolist()) for ids, _, _ in frames.values()]
        assert len(set(sets)) > 1, f"{prim}: the same ids on every frame; the filter should thin per frame"
        assert len(seen) > max(len(s) for s in sets)


def test_ids_of_the_unfiltered_bake_are_the_plan(groom, tmp_path):
    """Without the filter every planned sample is written: ids 0..n-1, in order, on every frame."""
    out = tmp_path / "gi.usda"
    run_cli("bake", groom, "--out", out, "--no-progress", "--curve-fraction", "0.05", "--no-filter", "--no-gi", check=0)
    for prim, frames in _samples(out).items():
        for t, (ids, _, _) in frames.items():
            assert np.array_equal(ids, np.arange(len(ids))), f"{prim} at {t}"
        _identity_map(frames)


def test_ids_agree_across_farm_chunks(groom, tmp_path):
    """A 2-chunk run (frames 1-2, then 3) gives each id the (curveIndex, u) of a single run."""
    single = tmp_path / "single.usdc"
    run_cli("bake", groom, "--out", single, "--no-progress", *FAST, check=0)
    a, b = tmp_path / "a.usdc", tmp_path / "b.usdc"
    run_cli("bake", groom, "--out", a, "--frames", "1:2", "--no-progress", *FAST, check=0)
    run_cli("bake", groom, "--out", b, "--frames", "3", "--no-progress", *FAST, check=0)
    ref = _samples(single)
    chunks = [_samples(a), _samples(b)]
    for prim in ref:
        want = _identity_map(ref[prim])
        got = _identity_map({**chunks[0][prim], **chunks[1][prim]})
        assert got == want
        for t in (1.0, 2.0, 3.0):
            frames = chunks[0][prim] if t < 3 else chunks[1][prim]
            assert np.array_equal(frames[t][0], ref[prim][t][0]), f"{prim} at {t}: ids differ from the single run"
    stitched = tmp_path / "stitched.usdc"
    run_cli("stitch", stitched, b, a, check=0)
    assert _samples(stitched).keys() == ref.keys()


def _edit_chunk(src, dst, edit):
    layer = Sdf.Layer.OpenAsAnonymous(str(src))
    for spec_path in [p for p in _points_paths(layer)]:
        edit(layer, spec_path)
    layer.Export(str(dst))


def _points_paths(layer):
    found = []
    layer.Traverse(Sdf.Path.absoluteRootPath, lambda p: found.append(p) if p.IsPrimPath() and layer.GetPrimAtPath(p).typeName == "Points" else None)
    return found


def test_stitch_refuses_chunks_whose_ids_disagree(groom, tmp_path):
    a, b = tmp_path / "a.usdc", tmp_path / "b.usdc"
    run_cli("bake", groom, "--out", a, "--frames", "1:2", "--no-progress", *FAST, check=0)
    run_cli("bake", groom, "--out", b, "--frames", "3", "--no-progress", *FAST, check=0)

    def shift(layer, prim):
        # As if frame 3 were planned from another input: every id off by one.
        path = prim.AppendProperty("ids")
        for t in layer.ListTimeSamplesForPath(path):
            layer.SetTimeSample(path, t, [int(i) + 1 for i in layer.QueryTimeSample(path, t)])

    def drop(layer, prim):
        layer.GetPrimAtPath(prim).RemoveProperty(layer.GetAttributeAtPath(prim.AppendProperty("ids")))

    for name, edit, words in (("shifted.usdc", shift, ["ids", "frame 3", "planned differently"]),
                              ("noids.usdc", drop, ["ids", "older hairgi", "rebake"])):
        bad = tmp_path / name
        _edit_chunk(b, bad, edit)
        out = tmp_path / "stitched.usdc"
        proc = run_cli("stitch", out, a, bad, check=2)
        for w in words:
            assert w in proc.stderr, proc.stderr
        assert str(bad) in proc.stderr and "/HairGI/" in proc.stderr
        assert not out.exists()
        assert "Traceback" not in proc.stderr
