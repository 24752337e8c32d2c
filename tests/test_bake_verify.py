"""`hairgi bake --verify N`: the report's `verify` section is what `hairgi verify`
computes on the same output with the same seed, and it sees a wrong bake."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

pytest.importorskip("embreex", reason="hairgi bake --verify needs embreex (pip install embreex==4.4.0.post1)")

from conftest import ROOT, bake_cli, run_cli  # noqa: E402

SAMPLES, RAYS = 64, 64
FLAGS = ("--verify", str(SAMPLES), "--verify-rays", str(RAYS))


@pytest.fixture(scope="module")
def groom2(tmp_path_factory):
    """The example groom, 200 curves, 2 frames (the temporal section needs two)."""
    d = tmp_path_factory.mktemp("bake_verify")
    src = d / "groom200.usda"
    subprocess.run([sys.executable, str(ROOT / "examples" / "make_groom.py"), str(src), "--curves", "200",
                    "--frames", "2"], check=True, capture_output=True)
    return src, d


@pytest.fixture(scope="module")
def verified(groom2):
    src, d = groom2
    out, rep, proc = bake_cli(src, d, *FLAGS, name="good.usda")
    return src, d, out, rep, proc


def test_report_verify_equals_hairgi_verify_on_the_same_output(verified):
    src, d, out, rep, proc = verified
    v = rep["verify"]
    assert (v["format"], v["samples"], v["rays"], v["seed"], v["max_distance"]) == ("hairgi.verify/1", SAMPLES, RAYS, 0, None)
    assert v["seconds"] > 0 and rep["seconds"] > 0
    kinds = sorted((p["prim"], p["kind"]) for p in v["prims"])
    assert kinds == [("/HairGI/World/Character/Hair", "hair"), ("/World/Character/Head", "mesh"),
                     ("/World/Character/Torso", "mesh")]
    for p in v["prims"]:
        assert [f["time"] for f in p["frames"]] == [1.0, 2.0]
        for f in p["frames"]:
            assert f["n"] > 30 and 0 <= f["mae"] <= f["rms"] and f["p95"] >= 0
        assert [(t["from"], t["to"]) for t in p["temporal"]] == [(1.0, 2.0)]
        assert p["temporal"][0]["n"] > 0
    # The one-line summary on stdout carries the pooled numbers.
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("hairgi: verify")]
    assert len(line) == 1 and f"hair MAE {v['overall']['hair']['mae']:.4f}" in line[0], proc.stdout

    js = d / "verify.json"
    run_cli("verify", src, out, "--samples", SAMPLES, "--rays", RAYS, "--seed", 0, "--json", js, check=0)
    ref = json.loads(js.read_text())
    assert ref["overall"] == v["overall"]
    by_prim = {p["prim"]: p for p in ref["prims"]}
    assert set(by_prim) == {p["prim"] for p in v["prims"]}
    for p in v["prims"]:
        r = by_prim[p["prim"]]
        assert p["temporal"] == r["temporal"], p["prim"]
        assert len(p["frames"]) == len(r["frames"])
        for f, g in zip(p["frames"], r["frames"]):
            for key in ("time", "n", "n_points", "mae", "rms", "p95", "bias", "noise_rms", "ours_mean", "truth_mean"):
                assert f[key] == g[key], (p["prim"], f["time"], key)


def test_a_wrong_bake_shows_a_larger_error(verified):
    src, d, _, good, _ = verified
    # A strong distance falloff drops almost all occlusion; the truth has none.
    _, bad, _ = bake_cli(src, d, *FLAGS, "--falloff", "exponential", "--falloff-power", "20", name="bad.usda")
    for kind in ("hair", "mesh"):
        g, b = good["verify"]["overall"][kind], bad["verify"]["overall"][kind]
        assert b["mae"] > 2 * g["mae"], (kind, g, b)
        assert b["bias"] < g["bias"] - 0.05, (kind, g, b)
    assert good["verify"]["overall"]["hair"]["mae"] < 0.1


@pytest.mark.parametrize("flags,message", [
    (("--verify", "0"), "--verify 0: expected a positive integer"),
    (("--verify", "8", "--verify-rays", "-1"), "--verify-rays -1: expected a positive integer"),
    (("--verify-rays", "8"), "--verify-rays: needs --verify N"),
])
def test_bad_verify_flags_fail_before_writing(groom2, flags, message):
    src, d = groom2
    out, report = d / "never.usda", d / "never.usda.report.json"
    proc = run_cli("bake", src, "--out", out, "--report", report, "--no-progress", *flags, check=2)
    assert message in proc.stderr
    assert not out.exists() and not report.exists()
