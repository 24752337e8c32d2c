"""The mutation fuzzer's fixed set (``tests/fuzz_usd.py``, ``IN_SUITE``): every mutant
exits 0, 1 or 2 with no traceback, panic, crash or hang, writes a sound output
or none, leaves no temporary file and never touches its input.

The bench (5,000 mutants) is ``python tests/fuzz_usd.py run --count 5000 --jobs 2``;
its last result is in ``docs/fuzz.md``.
"""

from __future__ import annotations

import random
from collections import Counter

import numpy as np
import pytest

import fuzz_usd


@pytest.fixture(scope="module")
def material(tmp_path_factory):
    return fuzz_usd.make_seeds(tmp_path_factory.mktemp("seeds"))


def test_fixed_mutant_set(tmp_path):
    records, work = fuzz_usd.run(**fuzz_usd.IN_SUITE, jobs=2, timeout=60, work=tmp_path / "fuzz")
    assert len(records) == fuzz_usd.IN_SUITE["count"] >= 200
    bad = [r for r in records if r["outcome"] not in fuzz_usd.GOOD + (fuzz_usd.NOT_MADE,)]
    shown = "\n".join(f"mutant {r['i']}: {r['outcome']} ({r['kind']} {r['seed_scene']}; {'; '.join(r['mutations'])})\n"
                      f"  hairgi {' '.join(r['argv'])}\n  {r['detail'][-1500:]}" for r in bad[:10])
    assert not bad, f"{len(bad)} mutant(s) broke the contract (rerun one: python tests/fuzz_usd.py show I DIR):\n{shown}"
    counts = Counter(r["outcome"] for r in records)
    # The set is not trivially passing: it reaches the reader's every verdict, every
    # command, every mutation kind, and a real subprocess for a share of it.
    assert counts["exit 0"] >= 40 and counts["exit 2"] >= 20 and counts["exit 1"] >= 1, counts
    assert counts[fuzz_usd.NOT_MADE] <= len(records) // 20, counts
    assert {r["kind"] for r in records} == {"bake", "stitch", "verify"}
    ops = {m.split(":")[0] for r in records for m in r["mutations"]}
    assert set(fuzz_usd.USD_OPS) | {"bytes"} <= ops, set(fuzz_usd.USD_OPS) - ops
    assert sum(r["mode"] == "subprocess" for r in records) >= 20
    assert any("--no-gi" not in r["argv"] for r in records if r["kind"] == "bake" and r["outcome"] == "exit 0")


def test_mutants_are_deterministic(material, tmp_path):
    for i in (0, 7, 31, 123):
        a = fuzz_usd.make_mutant(0, i, material, tmp_path / f"a{i}")
        b = fuzz_usd.make_mutant(0, i, material, tmp_path / f"b{i}")
        assert a["mutations"] == b["mutations"] and a["kind"] == b["kind"]
        for pa, pb in zip(a["inputs"], b["inputs"]):
            assert open(pa, "rb").read() == open(pb, "rb").read(), (i, pa)


def test_the_checker_finds_bad_outputs(material, tmp_path):
    """``check_output`` is what turns a bad layer into a failure: it must see NaN,
    ao outside [0, 1] and Points without one id per point."""
    from pxr import Sdf

    good = tmp_path / "good.usda"
    good.write_text(material["baked"]["gi"])
    assert fuzz_usd.check_output(str(good)) == []
    prim = "/HairGI/World/Character/Hair"
    for attr, edit, words in (("primvars:ao", lambda v: [float("nan")] + list(v)[1:], "non-finite"),
                              ("primvars:ao", lambda v: [1.5] + list(v)[1:], "outside [0, 1]"),
                              ("ids", lambda v: list(v)[1:], "ids")):
        layer = Sdf.Layer.OpenAsAnonymous(str(good))
        path = Sdf.Path(f"{prim}.{attr}")
        t = layer.ListTimeSamplesForPath(path)[0]
        layer.SetTimeSample(path, t, edit(layer.QueryTimeSample(path, t)))
        bad = tmp_path / f"bad_{words.split()[0]}.usda"
        layer.Export(str(bad))
        problems = fuzz_usd.check_output(str(bad))
        assert any(words in p for p in problems), (attr, problems)


def test_byte_mutations_change_the_file_reproducibly():
    data = b'#usda 1.0\n(\n    startTimeCode = 1\n)\ndef Xform "World" {\n    double3 xformOp:translate = (1, 2, 3)\n}\n'
    outs = {fuzz_usd.mutate_bytes(data, random.Random(f"x{k}"), text=True)[0] for k in range(20)}
    assert len(outs) > 10 and data not in outs
    again = {fuzz_usd.mutate_bytes(data, random.Random(f"x{k}"), text=True)[0] for k in range(20)}
    assert outs == again
    assert np.mean([len(o) for o in outs]) > 0
