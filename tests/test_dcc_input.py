"""Scenes as a DCC (Blender) exports them (issue 22): Radiance .hdr dome textures,
the dome's pole axis, hair without widths, the units of the defaults, the hair's
material colour, the resolution reported, the mesh surfel cap, subdivision
surfaces. Scenes from tests/dcc_scenes.py."""

from __future__ import annotations

import numpy as np
import pytest
from pxr import Usd, UsdGeom

import dcc_scenes
from conftest import bake_cli, run_cli

SPARSE = ("--curve-fraction", "1", "--threads", "2")


def _warnings(rep):
    return [w for f in rep["frame_reports"] for w in f.get("warnings", [])]


def _arrays(out, prim, *names):
    stage = Usd.Stage.Open(str(out))
    p = stage.GetPrimAtPath(prim)
    assert p.IsValid(), prim
    return [np.asarray(p.GetAttribute(n).Get(Usd.TimeCode.EarliestTime())) for n in names]


def _sky(tmp_path, name, top, bottom, h=4, w=4):
    tex = np.zeros((h, w, 3))
    tex[: h // 2] = top
    tex[h // 2:] = bottom
    path = tmp_path / name
    dcc_scenes.write_rgbe(path, tex)
    return path


# ------------------------------------------------------------------ item 1: .hdr textures

def test_radiance_hdr_dome_texture_is_read(tmp_path):
    """A dome with a Radiance .hdr texture bakes (exit 0, no warning), and its texels
    count: a uniform map of 1 gives the dome's colour alone, a sky bright above and
    black below lights the ground's top far more than the reverse."""
    results = {}
    for name, top, bottom in (("ones", 1.0, 1.0), ("sky", 1.0, 0.0), ("ground", 0.0, 1.0)):
        tex = _sky(tmp_path, f"{name}.hdr", top, bottom)
        src = dcc_scenes.tuft(tmp_path / f"{name}.usda", dome="DomeLight", dome_texture=tex, distant=False)
        out, rep, _ = bake_cli(src, tmp_path, *SPARSE, name=f"{name}_gi.usda")
        assert not _warnings(rep), _warnings(rep)
        (env,) = _arrays(out, "/World/Ground", "primvars:hairgi:environment")
        results[name] = env[:, 0]
    plain = dcc_scenes.tuft(tmp_path / "plain.usda", dome="DomeLight", distant=False)
    out, rep, _ = bake_cli(plain, tmp_path, *SPARSE, name="plain_gi.usda")
    (env_plain,) = _arrays(out, "/World/Ground", "primvars:hairgi:environment")
    np.testing.assert_allclose(results["ones"], env_plain[:, 0], rtol=1e-4, atol=1e-5)
    assert results["sky"].mean() > 5 * max(results["ground"].mean(), 1e-3), (results["sky"].mean(), results["ground"].mean())


def test_unreadable_texture_is_a_warning_and_the_light_is_kept(tmp_path):
    """A texture in a format not read (a PNG) is one warning naming the prim, the
    attribute, the file and the formats read; the light is kept with its colour
    alone (the same result as without a texture); --strict exits 1."""
    png = tmp_path / "sky.png"
    png.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(64))
    src = dcc_scenes.tuft(tmp_path / "png.usda", dome="DomeLight", dome_texture=png, distant=False)
    out, rep, proc = bake_cli(src, tmp_path, *SPARSE, name="png_gi.usda")
    warned = _warnings(rep)
    assert len(warned) == 1, warned
    w = warned[0]
    assert w["prim"] == "/World/Sky" and w["attribute"] == "inputs:texture:file", w
    assert "sky.png" in w["message"] and ".exr" in w["message"] and ".hdr" in w["message"], w
    (env,) = _arrays(out, "/World/Ground", "primvars:hairgi:environment")
    plain = dcc_scenes.tuft(tmp_path / "plain.usda", dome="DomeLight", distant=False)
    out_plain, _, _ = bake_cli(plain, tmp_path, *SPARSE, name="plain_gi.usda")
    (env_plain,) = _arrays(out_plain, "/World/Ground", "primvars:hairgi:environment")
    np.testing.assert_allclose(env, env_plain, rtol=1e-5, atol=1e-6)
    proc = run_cli("bake", src, "--out", tmp_path / "strict.usda", "--strict", "--no-progress", *SPARSE, check=1)
    assert "sky.png" in proc.stderr and "Traceback" not in proc.stderr


# ------------------------------------------------------------------ item 2: dome pole axis

def _ground_env(tmp_path, name, *extra, **scene):
    src = dcc_scenes.tuft(tmp_path / f"{name}.usda", distant=False, **scene)
    out, rep, _ = bake_cli(src, tmp_path, *SPARSE, *extra, name=f"{name}_gi.usda")
    (env,) = _arrays(out, "/World/Ground", "primvars:hairgi:environment")
    return env[:, 0], _warnings(rep)


def test_dome_pole_axis(tmp_path):
    """A sky bright above the horizon, the scene Y-up with a plain DomeLight (pole +Y)
    as the reference. Z-up: DomeLight_1 with poleAxis scene or Z, a plain DomeLight
    turned +90 degrees about X, and an unrotated plain DomeLight with --dome-pole z
    give the reference's light; poleAxis Y and the unrotated plain DomeLight (the
    schema's +Y pole, with one warning offering --dome-pole) put the sky sideways."""
    sky = _sky(tmp_path, "sky.hdr", 1.0, 0.0, h=8, w=4)
    ref, warned = _ground_env(tmp_path, "yup", up="Y", dome="DomeLight", dome_texture=sky)
    assert not warned, warned
    assert ref.mean() > 0.8, ref.mean()  # the sky's radiance (1) x the open fraction, cosine-weighted
    for name, extra, scene in (
        ("dome1_scene", (), dict(dome="DomeLight_1")),
        ("dome1_z", (), dict(dome="DomeLight_1", pole_axis="Z")),
        ("rotated", (), dict(dome="DomeLight", dome_rotate_x=90.0)),
        ("flag_z", ("--dome-pole", "z"), dict(dome="DomeLight")),
    ):
        env, warned = _ground_env(tmp_path, name, *extra, up="Z", dome_texture=sky, **scene)
        assert not warned, (name, warned)
        np.testing.assert_allclose(env, ref, rtol=2e-3, atol=2e-3, err_msg=name)
    sideways = []
    for name, extra, scene in (
        ("dome1_y", (), dict(dome="DomeLight_1", pole_axis="Y")),
        ("plain", (), dict(dome="DomeLight")),
        ("flag_y", ("--dome-pole", "y"), dict(dome="DomeLight")),
    ):
        env, warned = _ground_env(tmp_path, name, *extra, up="Z", dome_texture=sky, **scene)
        assert env.mean() < 0.75 * ref.mean(), (name, env.mean(), ref.mean())
        sideways.append(env)
        if name == "plain":
            assert len(warned) == 1 and warned[0]["prim"] == "/World/Sky" and "--dome-pole" in warned[0]["message"], warned
        else:
            assert not warned, (name, warned)
    np.testing.assert_allclose(sideways[0], sideways[1], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(sideways[1], sideways[2], rtol=1e-5, atol=1e-6)


def test_bad_pole_axis_is_a_warning(tmp_path):
    """poleAxis with a token outside scene / Y / Z: a warning naming the prim and the
    attribute, the stage's up axis used (as "scene")."""
    sky = _sky(tmp_path, "sky.hdr", 1.0, 0.0, h=8, w=4)
    ref, _ = _ground_env(tmp_path, "scene", up="Z", dome="DomeLight_1", dome_texture=sky)
    env, warned = _ground_env(tmp_path, "bogus", up="Z", dome="DomeLight_1", dome_texture=sky, pole_axis="X")
    assert len(warned) == 1 and warned[0]["attribute"] == "poleAxis" and "'X'" in warned[0]["message"], warned
    np.testing.assert_allclose(env, ref, rtol=1e-5, atol=1e-6)


# ------------------------------------------------------------------ item 3: missing widths

def test_missing_widths_warn_once_per_prim_and_follow_the_units(tmp_path):
    """Hair without widths: one warning per prim (not per frame) naming the prim and
    `widths`, counted by --strict; the default width is 0.1 mm in the stage's units
    (0.01 in centimetres, 1e-4 in metres), as the output's widths show."""
    for mpu, want in ((0.01, 0.01), (1.0, 1e-4)):
        src = dcc_scenes.tuft(tmp_path / f"nowidths_{mpu:g}.usda", metres_per_unit=mpu, widths=False)
        out, rep, _ = bake_cli(src, tmp_path, *SPARSE, "--frames", "1,2", name=f"nowidths_{mpu:g}_gi.usda")
        warned = [w for w in _warnings(rep) if w.get("attribute") == "widths"]
        assert len(warned) == 1 and warned[0]["prim"] == "/World/Hair", _warnings(rep)
        assert rep["n_warnings"] == len(_warnings(rep))
        assert rep["params"]["bake"]["default_width"] == pytest.approx(want)
        assert rep["scene"]["derived"]["bake.default_width"]["metres"] == pytest.approx(1e-4)
        (w,) = _arrays(out, "/HairGI/World/Hair", "widths")
        np.testing.assert_allclose(w, want, rtol=1e-5)
        proc = run_cli("bake", src, "--out", tmp_path / "strict.usda", "--strict", "--no-progress", *SPARSE, check=1)
        assert "/World/Hair" in proc.stderr and "widths" in proc.stderr
    # A given --default-width is kept as given (scene units), and said nowhere as derived.
    src = dcc_scenes.tuft(tmp_path / "given.usda", metres_per_unit=1.0, widths=False)
    _, rep, _ = bake_cli(src, tmp_path, *SPARSE, "--params", '{"bake": {"default_width": 0.0005}}', name="given_gi.usda")
    assert rep["params"]["bake"]["default_width"] == pytest.approx(0.0005)
    assert "bake.default_width" not in rep["scene"]["derived"]


# ------------------------------------------------------------------ item 4: --bias and units

def _points_ao(out, prim):
    p, ao = _arrays(out, prim, "points", "primvars:ao")
    return p, ao


def test_metres_and_centimetres_agree(tmp_path):
    """The same scene exported in centimetres and in metres: the default bias follows
    metersPerUnit (1e-5 m), and the AO of hair and ground agree within noise; with the
    core's fixed 0.001 (1 mm in the metre scene) they do not."""
    cm = dcc_scenes.tuft(tmp_path / "cm.usda", metres_per_unit=0.01)
    m = dcc_scenes.tuft(tmp_path / "m.usda", metres_per_unit=1.0)
    out_cm, rep_cm, _ = bake_cli(cm, tmp_path, *SPARSE, name="cm_gi.usda")
    out_m, rep_m, _ = bake_cli(m, tmp_path, *SPARSE, name="m_gi.usda")
    assert rep_cm["params"]["gi"]["bias"] == pytest.approx(1e-3) and rep_m["params"]["gi"]["bias"] == pytest.approx(1e-5)
    assert rep_m["scene"]["meters_per_unit"] == 1.0 and rep_m["scene"]["derived"]["gi.bias"]["metres"] == pytest.approx(1e-5)

    def compare(out_a, out_b):
        p_a, ao_a = _points_ao(out_a, "/HairGI/World/Hair")
        p_b, ao_b = _points_ao(out_b, "/HairGI/World/Hair")
        assert len(p_a) == len(p_b) and len(p_a) > 100
        np.testing.assert_allclose(p_a * 0.01, p_b, atol=1e-6)  # the same points
        (g_a,) = _arrays(out_a, "/World/Ground", "primvars:ao")
        (g_b,) = _arrays(out_b, "/World/Ground", "primvars:ao")
        return np.abs(ao_a - ao_b), np.abs(g_a - g_b), ao_a.mean() - ao_b.mean()

    # Noise: the GI's clusters are chosen from float positions, so a scene and the
    # same scene 0.1% larger differ by max 0.045, p99 0.021, mean 0.001 at the
    # hair points (measured); metres against centimetres: 0.051, 0.031, 0.0007.
    hair, ground, mean = compare(out_cm, out_m)
    assert hair.max() < 0.08 and np.percentile(hair, 99) < 0.05 and abs(mean) < 0.003, (hair.max(), mean)
    assert ground.max() < 0.01, ground.max()
    # The core's fixed 0.001 is 1 mm in metres: up to 0.99 apart, mean 0.07.
    out_old, _, _ = bake_cli(m, tmp_path, *SPARSE, "--bias", "0.001", name="m_old_gi.usda")
    hair_old, _, mean_old = compare(out_cm, out_old)
    assert hair_old.max() > 0.5 and abs(mean_old) > 0.03, (hair_old.max(), mean_old)


# ------------------------------------------------------------------ item 7

def test_hair_material_colour_bleeds(tmp_path):
    """The hair's bound UsdPreviewSurface diffuseColor is its albedo: red hair bleeds
    red onto the ground under a distant light; grey hair (0.18) does not."""
    src = dcc_scenes.tuft(tmp_path / "red.usda", hair_material=(0.9, 0.05, 0.05))
    out, rep, _ = bake_cli(src, tmp_path, *SPARSE, name="red_gi.usda")
    assert not _warnings(rep), _warnings(rep)
    (ind,) = _arrays(out, "/World/Ground", "primvars:indirect")
    lit = ind.sum(axis=1) > 0
    assert lit.sum() > 40, lit.sum()
    assert np.median(ind[lit, 0] / ind[lit, 1]) > 3.0, np.median(ind[lit, 0] / ind[lit, 1])  # 18 measured
    src = dcc_scenes.tuft(tmp_path / "grey.usda")
    out, _, _ = bake_cli(src, tmp_path, *SPARSE, name="grey_gi.usda")
    (ind,) = _arrays(out, "/World/Ground", "primvars:indirect")
    lit = ind.sum(axis=1) > 0
    assert lit.sum() > 40, lit.sum()
    np.testing.assert_allclose(ind[lit, 0], ind[lit, 1], rtol=1e-5)


def test_report_says_which_resolution(tmp_path, fixtures_dir):
    """scene.resolution: the default 1920 x 1080, --resolution, or the render settings'."""
    src = dcc_scenes.tuft(tmp_path / "t.usda")
    _, rep, proc = bake_cli(src, tmp_path, *SPARSE, "--no-gi", name="a.usda")
    assert rep["scene"]["resolution"] == {"width": 1920, "height": 1080, "source": "default",
                                          "note": rep["scene"]["resolution"]["note"]}
    _, rep, _ = bake_cli(src, tmp_path, *SPARSE, "--no-gi", "--resolution", "640x480", name="b.usda")
    assert (rep["scene"]["resolution"]["width"], rep["scene"]["resolution"]["source"]) == (640, "argument")
    stage = Usd.Stage.Open(str(src))
    from pxr import UsdRender, Gf
    rs = UsdRender.Settings.Define(stage, "/Render/Settings")
    rs.CreateResolutionAttr(Gf.Vec2i(320, 200))
    stage.SetMetadata("renderSettingsPrimPath", "/Render/Settings")
    stage.Save()
    _, rep, _ = bake_cli(src, tmp_path, *SPARSE, "--no-gi", name="c.usda")
    res = rep["scene"]["resolution"]
    assert (res["width"], res["height"], res["source"]) == (320, 200, "render settings") and "/Render/Settings" in res["note"]


# ------------------------------------------------------------------ item 5: n-gons

def _torso_against_truth(tmp_path, name, **scene):
    """Per vertex of the 32-sided cylinder beside the tuft: hairgi's AO and Embree's
    (hairgi.verify, every vertex, 512 rays)."""
    from hairgi import verify as hv

    src = dcc_scenes.tuft(tmp_path / f"{name}.usda", ngon=32, distant=False, **scene)
    out, rep, _ = bake_cli(src, tmp_path, *SPARSE, name=f"{name}_gi.usda")
    per_point = {}
    hv.verify(Usd.Stage.Open(str(src)), Usd.Stage.Open(str(out)), samples=1000, rays=512, per_point=per_point, truth="tubes")
    (idx, ours, truth, se), = [v for (path, _), v in per_point.items() if path == "/World/Torso"]
    return idx, ours, truth, rep


def test_ngon_caps_take_their_ao_from_the_surface_around_each_vertex(tmp_path):
    """A cylinder with 32-gon caps (as Blender writes one): every vertex's AO within
    0.1 of ray tracing, the rim's as well as the rest; the triangulate stage says it
    split them. Measured: max 0.056, mean 0.015. Split as a fan from the first
    corner (as before), 8 rim vertices were at 0.73-0.78 where the truth is
    0.21-0.35: max 0.52, mean 0.125."""
    idx, ours, truth, rep = _torso_against_truth(tmp_path, "ngon")
    assert len(idx) == 64
    err = np.abs(ours - truth)
    assert err.max() < 0.1 and err.mean() < 0.04, (err.max(), err.mean(), idx[np.argmax(err)])
    tri = [s for s in rep["frame_reports"][0]["stages"] if s["stage"] == "triangulate"][0]
    torso = [m for m in tri["stats"] if m["polygons_poked"]]
    assert len(torso) == 1 and torso[0]["polygons_poked"] == 2, tri["stats"]


# ------------------------------------------------------------------ item 5: subdivision surfaces

def test_subdivision_surface_is_baked_as_its_cage_with_a_warning(tmp_path):
    """A Mesh whose subdivisionScheme is catmullClark, authored or USD's fallback, is
    baked as its control cage with one warning per mesh (not per frame) naming the
    prim and the attribute; --strict exits 1. "none" says nothing."""
    for name, scene in (("authored", dict(catmull_clark=True)), ("fallback", dict(subdivision_authored=False))):
        src = dcc_scenes.tuft(tmp_path / f"{name}.usda", **scene)
        out, rep, _ = bake_cli(src, tmp_path, *SPARSE, "--no-gi", "--frames", "1,2", name=f"{name}_gi.usda")
        warned = [w for w in _warnings(rep) if w.get("attribute") == "subdivisionScheme"]
        assert [w["prim"] for w in warned] == ["/World/Ground"], _warnings(rep)
        assert "catmullClark" in warned[0]["message"] and "cage" in warned[0]["message"], warned
        assert ("not authored" in warned[0]["message"]) == (name == "fallback"), warned
        proc = run_cli("bake", src, "--out", tmp_path / "strict.usda", "--strict", "--no-progress", "--no-gi", check=1)
        assert "subdivisionScheme" in proc.stderr
    src = dcc_scenes.tuft(tmp_path / "none.usda")
    run_cli("bake", src, "--out", tmp_path / "none_gi.usda", "--strict", "--no-progress", "--no-gi", check=0)


# ------------------------------------------------------------------ item 7: the mesh surfel cap

def test_huge_triangle_with_a_small_mesh_spacing_is_capped(tmp_path):
    """--mesh-spacing 0.0001 on a 16 cm ground asks for 2.1e9 mesh surfels (128
    triangles, each at the GI's own limit of 4096² pieces): the GI caps them
    (pipeline::MAX_MESH_SURFELS, 2M) with a warning naming the mesh and both
    spacings, in bounded memory, and still bakes."""
    import resource

    src = dcc_scenes.tuft(tmp_path / "t.usda", n_side=4, distant=False)
    out, rep, proc = bake_cli(src, tmp_path, *SPARSE, "--mesh-spacing", "0.0001", name="t_gi.usda")
    warned = [w for w in _warnings(rep) if "mesh surfels" in w["message"]]
    assert len(warned) == 1 and warned[0]["prim"] == "/World/Ground" and "0.0001" in warned[0]["message"], _warnings(rep)
    surfels = [s for s in rep["frame_reports"][0]["stages"] if s["stage"] == "surfels"][0]["stats"]
    assert surfels["mesh_surfels_capped"] and surfels["mesh_surfels"] <= 2_000_000 and surfels["mesh_spacing"] > 0.0001, surfels
    (ao,) = _arrays(out, "/World/Ground", "primvars:ao")
    assert len(ao) == 81 and np.isfinite(ao).all()
    assert resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss < 3 * 1024 * 1024  # KB: under 3 GB
    proc = run_cli("bake", src, "--out", tmp_path / "strict.usda", "--strict", "--no-progress", *SPARSE,
                   "--mesh-spacing", "0.0001", check=1)
    assert "mesh surfels" in proc.stderr
