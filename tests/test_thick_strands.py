"""Hair that is thick against its spacing (dreadlocks, stylised hair, a DCC's default
strand radius) holds the same AO bounds as fine hair: the `locks` groom of
make_groom.py (400 strands 0.9 cm wide at the root, about their spacing), baked at
the defaults with `--no-fade`, against Embree's native round curves.

Before the near field ray-cast wide strands as opaque tubes, this groom's hair AO
was 0.06 too open (MAE 0.088); with the far hair as the fibre volume of strands
half a voxel wide, 0.015 too dark."""

from __future__ import annotations

import subprocess
import sys

import pytest

pytest.importorskip("embreex", reason="hairgi bake --verify needs embreex (pip install embreex==4.4.0.post1)")

from conftest import ROOT, bake_cli  # noqa: E402


@pytest.fixture(scope="module")
def locks(tmp_path_factory):
    from hairgi import verify as hv

    try:
        hv.resolve_truth("native")
    except ImportError as exc:
        pytest.skip(f"native round-curve truth unavailable ({exc})")
    d = tmp_path_factory.mktemp("locks")
    src = d / "locks.usdc"
    subprocess.run([sys.executable, str(ROOT / "examples" / "make_groom.py"), str(src), "--style", "locks",
                    "--frames", "1"], check=True, capture_output=True)
    out, rep, _ = bake_cli(src, d, "--no-fade", "--verify", "300", "--verify-rays", "1024", "--verify-truth", "native",
                           name="locks_gi.usdc")
    return rep


def test_thick_strands_hold_the_hair_bounds(locks):
    hair = [p for p in locks["verify"]["prims"] if p["kind"] == "hair"]
    assert hair
    for prim in hair:
        for f in prim["frames"]:
            assert f["n"] >= 250, f
            assert f["mae"] <= 0.03, f
            assert abs(f["bias"]) <= 0.01, f


def test_thick_strands_are_left_to_the_cluster_far_field_and_the_report_says_why(locks):
    for fr in locks["frame_reports"]:
        gi = next(s for s in fr["stages"] if s["stage"] == "gi")["stats"]
        assert gi["far"]["model"] == "clusters"
        assert gi["far"]["thick_fraction"] > 0.5
        assert "wider than a quarter of the voxel" in gi["far"]["fallback"]
        # The near strands wider than three pixels are ray-cast.
        assert gi["mean_near_raster"] > 1.0, gi["mean_near_raster"]
