"""The run report and the parameters against their JSON Schemas
(schemas/report.schema.json, schemas/params.schema.json), on real runs."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest
from jsonschema import Draft202012Validator
from referencing import Registry, Resource

import hairgi
from hairgi import _core
from pxr import Usd

from conftest import ROOT, bake_cli

SCHEMAS = ROOT / "schemas"
REPORT_SCHEMA = json.loads((SCHEMAS / "report.schema.json").read_text())
PARAMS_SCHEMA = json.loads((SCHEMAS / "params.schema.json").read_text())
_REGISTRY = Registry().with_resources([(s["$id"], Resource.from_contents(s)) for s in (REPORT_SCHEMA, PARAMS_SCHEMA)])
REPORT = Draft202012Validator(REPORT_SCHEMA, registry=_REGISTRY)
PARAMS = Draft202012Validator(PARAMS_SCHEMA, registry=_REGISTRY)
# Fixtures that must bake cleanly (exit 0); any other fixture that does is checked too.
CLEAN = {"all_bases", "single_curve", "curves_only", "no_lights", "groom_small", "groom_small_offset",
         "groom_small_scaled", "meshes_only", "nonplanar_mesh", "empty_stage"}


def _errors(validator, instance):
    return sorted(f"{'/'.join(map(str, e.absolute_path))}: {e.message}" for e in validator.iter_errors(instance))


@pytest.fixture(scope="module")
def reports(groom, fixtures_dir, tmp_path_factory):
    """name -> report dict, from real CLI runs: the example groom and every fixture that bakes with exit 0."""
    out_dir = tmp_path_factory.mktemp("report_runs")
    runs = {}
    _, rep, _ = bake_cli(groom, out_dir, name="groom.usdc")
    runs["example_groom"] = rep
    _, rep, _ = bake_cli(groom, out_dir, "--no-filter", "--no-fade", "--no-gi", name="groom_bake_only.usda")
    runs["example_groom_bake_only"] = rep
    for src in sorted(Path(fixtures_dir).glob("*.usda")):
        out, rep, proc = bake_cli(src, out_dir, name=src.stem + "_gi.usda", check=None)
        if proc.returncode == 0:
            runs[src.stem] = json.loads((out_dir / (src.stem + "_gi.usda.report.json")).read_text())
    missing = CLEAN - set(runs)
    assert not missing, f"fixtures that should bake cleanly did not: {sorted(missing)}"
    return runs


def test_the_schemas_are_valid_draft_2020_12():
    Draft202012Validator.check_schema(REPORT_SCHEMA)
    Draft202012Validator.check_schema(PARAMS_SCHEMA)
    assert REPORT_SCHEMA["properties"]["format"]["const"] == "hairgi.report/1"


def test_every_real_report_is_valid(reports):
    assert len(reports) >= len(CLEAN) + 2
    for name, rep in reports.items():
        assert _errors(REPORT, rep) == [], name
        # What the schema cannot say.
        assert len(rep["frames"]) == len(rep["frame_reports"]), name
        assert rep["frames"] == [f["time"] for f in rep["frame_reports"]], name
        assert rep["n_warnings"] == sum(len(f["warnings"]) for f in rep["frame_reports"]), name
        for frame in rep["frame_reports"]:
            assert [s["stage"] for s in frame["stages"]][0] == "read" and frame["stages"][-1]["stage"] == "write", name
            for hp in frame["hair_prims"]:
                assert hp["valid_curves"] <= hp["curves"], (name, hp)
                assert len(hp["invalid_curves"]) == min(hp["curves"] - hp["valid_curves"], 1000), (name, hp)


def test_reports_cover_the_optional_shapes(reports):
    """The runs exercise what the schema allows: skipped stages, warnings with a
    curve, left-out prims, default-time frames and animated ones."""
    flat = [f for rep in reports.values() for f in rep["frame_reports"]]
    assert any(f["skipped_stages"] for f in flat)
    assert any(w.get("curve") is not None for f in flat for w in f["warnings"])
    assert any(rep["left_out"] for rep in reports.values())
    assert any(f["time"] is None for f in flat) and any(f["time"] is not None for f in flat)
    assert any(s.get("stats") is not None for f in flat for s in f["stages"])


def test_in_memory_bake_report_is_valid(fixtures_dir):
    src = fixtures_dir / "groom_small.usda"
    result = hairgi.bake(Usd.Stage.Open(str(src)), None, input_path=str(src))
    rep = json.loads(json.dumps(result.report))
    assert rep["output"] is None
    assert _errors(REPORT, rep) == []


def test_a_broken_report_fails(reports):
    good = reports["example_groom"]
    assert _errors(REPORT, good) == []

    def broken(edit):
        rep = copy.deepcopy(good)
        edit(rep)
        return _errors(REPORT, rep)

    assert broken(lambda r: r.pop("frame_reports"))
    assert broken(lambda r: r.pop("format"))
    assert broken(lambda r: r.update(format="hairgi.report/2"))
    assert broken(lambda r: r["plan"].pop("origin"))
    assert broken(lambda r: r["frame_reports"][0]["stages"][0].pop("seconds"))
    assert broken(lambda r: r["frame_reports"][0].pop("time"))
    assert broken(lambda r: r["frame_reports"][0]["stages"][1].update(n_out=-1))
    assert broken(lambda r: r["frame_reports"][0].update(extra=1))
    assert broken(lambda r: r.update(surprise=True))
    assert broken(lambda r: r["params"]["gi"].pop("bias"))
    assert broken(lambda r: r["params"]["filter"].update(radious=1.0))
    assert broken(lambda r: r["left_out"].append({"prim": "/X"}))
    assert broken(lambda r: r["frame_reports"][0]["warnings"].append({"prim": "/X", "message": "m", "curve": -1}))
    # A stage's stats are its own: any object is fine.
    assert not broken(lambda r: r["frame_reports"][0]["stages"][1].update(stats={"anything": [1, "two"]}))


# ------------------------------------------------------------------ parameters


def _params_json(params):
    return json.loads(_core.Session(json.dumps(params), 1, False).params_json())


def _schema_defaults(schema):
    return {section: {k: v["default"] for k, v in body["properties"].items()}
            for section, body in schema["properties"].items()}


def test_params_json_of_the_core_is_valid_and_matches_the_schema():
    echoed = _params_json({})
    assert _errors(PARAMS, echoed) == []
    # Every field of the Rust Params is in the schema, with the core's default, and nothing else.
    assert _schema_defaults(PARAMS_SCHEMA) == echoed
    for section, body in PARAMS_SCHEMA["properties"].items():
        assert body["description"], section
        for name, field in body["properties"].items():
            assert field.get("description"), (section, name)


@pytest.mark.parametrize("params", [
    {"filter": {"radius": 0.5, "eval_spacing": 0.0, "neighbour_fraction": 0.5}},
    {"bake": {"spacing": 0.1, "curve_fraction": 1.0, "seed": 7, "default_color": [0.3, 0.2, 0.1]}},
    {"fade": {"distance": 0.2, "falloff": "linear", "min_weight": 0.0}},
    {"gi": {"mode": "exact", "falloff": "polynomial", "max_distance": 2.0, "bent_normals": True, "bounces": 2,
            "mesh_spacing": 0.3, "cone_angle": 45.0}},
    {"stages": {"filter": False, "fade": False, "gi": False, "transfer": False}},
    {"transfer": {"k": 1, "kernel": "smooth", "same_prim": False}},
])
def test_params_json_is_valid_for_non_default_parameters(params):
    assert _errors(PARAMS, params) == []
    echoed = _params_json(params)
    assert _errors(PARAMS, echoed) == []
    for section, values in params.items():
        for key, value in values.items():
            assert echoed[section][key] == pytest.approx(value), (section, key)


@pytest.mark.parametrize("params", [
    {"bogus": {}},
    {"filter": {"radious": 0.5}},
    {"bake": {"curve_fraction": 0.0}},
    {"bake": {"curve_fraction": 1.5}},
    {"bake": {"pixels_per_point": -1.0}},
    {"bake": {"default_width": -0.1}},
    {"bake": {"default_color": [0.1, -0.2, 0.1]}},
    {"fade": {"min_weight": 1.0}},
    {"fade": {"falloff": "cubic"}},
    {"gi": {"mode": "fast"}},
    {"stages": {"gi": "yes"}},
    {"transfer": {"k": 0}},
    {"transfer": {"k": 65}},
    {"transfer": {"kernel": "gaussian"}},
])
def test_parameters_the_core_rejects_fail_the_schema(params):
    assert _errors(PARAMS, params), params
    with pytest.raises(ValueError):
        _core.Session(json.dumps(params), 1, False)


# ------------------------------------------------------------------ bake --verify


def test_a_report_with_verify_is_valid(fixtures_dir, tmp_path):
    pytest.importorskip("embreex", reason="hairgi bake --verify needs embreex")
    _, rep, _ = bake_cli(fixtures_dir / "groom_small.usda", tmp_path, "--verify", "24", "--verify-rays", "16",
                         name="groom_small_verified.usda")
    assert _errors(REPORT, rep) == []
    v = rep["verify"]
    assert {p["kind"] for p in v["prims"]} == {"hair", "mesh"} and set(v["overall"]) == {"hair", "mesh"}
    assert all(f["n"] > 0 for p in v["prims"] for f in p["frames"])

    def broken(edit):
        r = copy.deepcopy(rep)
        edit(r["verify"])
        return _errors(REPORT, r)

    assert broken(lambda v: v.pop("overall"))
    assert broken(lambda v: v.update(format="hairgi.verify/2"))
    assert broken(lambda v: v.update(rays=0))
    assert broken(lambda v: v["prims"][0]["frames"][0].pop("rms"))
    assert broken(lambda v: v["prims"][0]["frames"][0].update(mae=-0.1))
    assert broken(lambda v: v["prims"][0].update(kind="curves"))
    assert broken(lambda v: v["overall"]["hair"].pop("mae"))
    assert broken(lambda v: v["prims"][0]["temporal"].append({"from": 1.0, "to": 2.0}))
    assert broken(lambda v: v.update(extra=1))
    # A frame where nothing could be compared: n 0 and the reason, no numbers.
    assert not broken(lambda v: v["prims"][0]["frames"].append({"time": None, "n": 0, "error": "why"}))
