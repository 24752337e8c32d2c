"""``hairgi bake --preview``: the image exists, decodes, shows the hair where it
projects, with the AO of the output layer, and is darker where the occlusion is:
every curve as a ribbon shaded by its per-CV ao (the default), or the baked
points as discs (``--preview-hair points``)."""

from __future__ import annotations

import json
import struct
import zlib

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, Vt

from conftest import bake_cli, run_cli

BACKGROUND = (46, 50, 58)  # hairgi.preview / src/preview.rs BACKGROUND_SRGB
PANEL_W = 320


# -- a minimal PNG reader (8-bit RGB, non-interlaced: what the preview writes) --

def read_png(path):
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", "not a PNG"
    pos, idat, ihdr = 8, b"", None
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos:pos + 4])
        kind, body = data[pos + 4:pos + 8], data[pos + 8:pos + 8 + length]
        (crc,) = struct.unpack(">I", data[pos + 8 + length:pos + 12 + length])
        assert zlib.crc32(kind + body) == crc, f"bad CRC in {kind!r}"
        if kind == b"IHDR":
            ihdr = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat += body
        pos += 12 + length
    w, h, depth, color, _, _, interlace = ihdr
    assert (depth, color, interlace) == (8, 2, 0), ihdr
    raw = np.frombuffer(zlib.decompress(idat), dtype=np.uint8).reshape(h, 1 + 3 * w)
    out = np.zeros((h, 3 * w), dtype=np.int32)
    for y in range(h):
        f, line = raw[y, 0], raw[y, 1:].astype(np.int32)
        prev = out[y - 1] if y > 0 else np.zeros(3 * w, dtype=np.int32)
        if f == 0:
            row = line
        elif f == 1:
            row = np.cumsum(line.reshape(w, 3), axis=0).reshape(-1) % 256
        elif f == 2:
            row = (line + prev) % 256
        else:
            row = np.zeros(3 * w, dtype=np.int32)
            for i in range(3 * w):
                a = row[i - 3] if i >= 3 else 0
                b = prev[i]
                c = prev[i - 3] if i >= 3 else 0
                if f == 3:
                    pred = (a + b) // 2
                else:
                    p = a + b - c
                    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
                    pred = a if pa <= pb and pa <= pc else (b if pb <= pc else c)
                row[i] = (line[i] + pred) % 256
        out[y] = row
    return out.reshape(h, w, 3)


def srgb8(linear):
    c = np.clip(np.asarray(linear, dtype=np.float64), 0.0, 1.0)
    s = np.where(c <= 0.0031308, 12.92 * c, 1.055 * c ** (1 / 2.4) - 0.055)
    return np.floor(s * 255 + 0.5).astype(np.int32)


# -- the scene: a clump of hair standing on a plane, seen from above at an angle --

def _look_at(eye, target):
    view = Gf.Matrix4d().SetLookAt(Gf.Vec3d(*eye), Gf.Vec3d(*target), Gf.Vec3d(0, 1, 0))
    return view.GetInverse()


def write_scene(path, camera=True, frames=(1, 2)):
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    stage.SetStartTimeCode(frames[0])
    stage.SetEndTimeCode(frames[-1])
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    n = 41  # plane grid, 24 x 24 units
    xs = np.linspace(-12, 12, n)
    pts = [Gf.Vec3f(float(x), 0.0, float(z)) for z in xs for x in xs]
    idx = []
    for j in range(n - 1):
        for i in range(n - 1):
            a = j * n + i
            idx += [a, a + n, a + n + 1, a + 1]  # counter-clockwise seen from +Y
    plane = UsdGeom.Mesh.Define(stage, "/World/Ground")
    plane.CreatePointsAttr(Vt.Vec3fArray(pts))
    plane.CreateFaceVertexCountsAttr(Vt.IntArray([4] * ((n - 1) ** 2)))
    plane.CreateFaceVertexIndicesAttr(Vt.IntArray(idx))
    plane.CreateDisplayColorAttr(Vt.Vec3fArray([Gf.Vec3f(0.6, 0.5, 0.4)]))
    rng = np.random.default_rng(3)
    n_curves, n_cvs = 300, 8
    curves = UsdGeom.BasisCurves.Define(stage, "/World/Hair")
    curves.CreateTypeAttr(UsdGeom.Tokens.linear)
    curves.CreateCurveVertexCountsAttr(Vt.IntArray([n_cvs] * n_curves))
    roots = rng.uniform(-1, 1, (n_curves, 2)) * 1.2
    for k, t in enumerate(frames):
        cv = []
        for r in roots:
            for s in np.linspace(0, 1, n_cvs):
                sway = 0.2 * k * s
                cv.append(Gf.Vec3f(float(r[0] * (1 + 0.3 * s) + sway), float(0.05 + 4.0 * s), float(r[1] * (1 + 0.3 * s))))
        curves.GetPointsAttr().Set(Vt.Vec3fArray(cv), t)
    curves.CreateWidthsAttr(Vt.FloatArray([0.04]))
    curves.SetWidthsInterpolation(UsdGeom.Tokens.constant)
    curves.CreateDisplayColorAttr(Vt.Vec3fArray([Gf.Vec3f(0.4, 0.3, 0.2)]))
    key = UsdLux.DistantLight.Define(stage, "/World/Key")
    key.CreateIntensityAttr(2.0)
    key.AddRotateXYZOp().Set(Gf.Vec3f(-60.0, 20.0, 0.0))
    if camera:
        cam = UsdGeom.Camera.Define(stage, "/World/Camera")
        cam.CreateFocalLengthAttr(35.0)
        cam.CreateHorizontalApertureAttr(36.0)
        cam.CreateVerticalApertureAttr(20.25)
        cam.CreateClippingRangeAttr(Gf.Vec2f(0.1, 1000.0))
        cam.AddTransformOp().Set(_look_at((0.0, 11.0, 15.0), (0.0, 1.5, 0.0)))
    stage.GetRootLayer().Save()
    return path


@pytest.fixture(scope="module")
def clump(tmp_path_factory):
    return write_scene(tmp_path_factory.mktemp("clump") / "clump.usda")


@pytest.fixture(scope="module")
def baked(clump, tmp_path_factory):
    """The points view: hair points as the GI's surfel discs."""
    d = tmp_path_factory.mktemp("clump_out")
    out, rep, proc = bake_cli(clump, d, "--frames", "1", "--preview", d / "p.png", "--preview-width", PANEL_W,
                              "--preview-hair", "points")
    return out, rep, read_png(d / "p.png"), proc


@pytest.fixture(scope="module")
def baked_width(clump, tmp_path_factory):
    """Hair points as discs of their width: the pixel under each point is that point's (or a nearer one's)."""
    d = tmp_path_factory.mktemp("clump_out_width")
    out, rep, proc = bake_cli(clump, d, "--frames", "1", "--preview", d / "p.png", "--preview-width", PANEL_W,
                              "--preview-hair", "points", "--preview-discs", "width")
    return out, rep, read_png(d / "p.png"), proc


def _preview_stage(rep):
    (stage,) = [s for s in rep["frame_reports"][0]["stages"] if s["stage"] == "preview"]
    return stage


def _clip_from_world(src, time, resolution):
    from hairgi import usd_io  # the projection the bake itself uses

    cam = usd_io.read_camera(src.GetPrimAtPath("/World/Camera"), Usd.TimeCode(time), resolution)
    return np.asarray(cam["clip_from_world"], dtype=np.float64).reshape(4, 4)


def _project(points, m, w, h):
    p = np.c_[np.asarray(points, dtype=np.float64), np.ones(len(points))] @ m  # USD: row vectors
    ndc = p[:, :3] / p[:, 3:4]
    return (ndc[:, 0] * 0.5 + 0.5) * w, (0.5 - ndc[:, 1] * 0.5) * h


def test_preview_is_written_and_decodes(baked):
    out, rep, img, proc = baked
    assert out.exists()
    # The scene has a light: two panels, ao | indirect, at the camera's aspect (1920 x 1080 default).
    assert img.shape == (PANEL_W * 9 // 16, 2 * PANEL_W, 3)
    assert "hairgi: preview" in proc.stdout
    (entry,) = rep["preview"]
    assert entry["camera"] == "/World/Camera" and entry["width"] == PANEL_W and entry["time"] == 1.0
    (stage,) = [s for s in rep["frame_reports"][0]["stages"] if s["stage"] == "preview"]
    # The report, with its preview entries, passes the report schema; the schema does check them.
    from test_report_schema import REPORT, _errors

    assert _errors(REPORT, rep) == []
    broken = json.loads(json.dumps(rep))
    del broken["preview"][0]["path"]
    assert any("path" in e for e in _errors(REPORT, broken))
    assert stage["n_out"] == int((img[:, :PANEL_W] != BACKGROUND).any(axis=2).sum())
    # The AO panel is grey, the background slate; the indirect panel has colour.
    ao_panel = img[:, :PANEL_W]
    fg = (ao_panel != BACKGROUND).any(axis=2)
    assert fg.mean() > 0.2
    assert (ao_panel[fg][:, 0] == ao_panel[fg][:, 2]).all()
    # Among the indirect pixels bright enough to see (the ground far from the
    # clump gets a few 1e-5 of the hair's bounce: 8-bit levels 0 to 3), nearly
    # all are coloured.
    ind = img[:, PANEL_W:][fg].astype(int)
    seen = ind.max(axis=1) >= 4
    assert seen.mean() > 0.03
    assert (ind[seen][:, 0] != ind[seen][:, 2]).mean() > 0.9


def test_hair_pixels_show_the_hair_ao_of_the_layer(baked_width, clump):
    out, rep, img, _ = baked_width
    assert rep["preview"][0]["discs"] == "width"
    h, w = img.shape[0], PANEL_W
    stage = Usd.Stage.Open(str(out))
    prim = stage.GetPrimAtPath("/HairGI/World/Hair")
    p = np.asarray(UsdGeom.Points(prim).GetPointsAttr().Get(1.0))
    ao = np.asarray(prim.GetAttribute("primvars:ao").Get(1.0))
    assert len(p) > 200 and ao.max() > ao.min()
    x, y = _project(p, _clip_from_world(Usd.Stage.Open(str(clump)), 1.0, (1920, 1080)), w, h)
    inside = (x >= 0) & (x < w) & (y >= 0) & (y < h)
    assert inside.mean() > 0.99  # the clump is in view
    px = img[y[inside].astype(int), x[inside].astype(int)]
    # Where a hair point projects, the pixel is not background and shows 1 - ao of that
    # point or of another hair point in front of it (a point's own grey within 1 level).
    assert (px != BACKGROUND).any(axis=1).all()
    expected = srgb8(1.0 - ao[inside])
    own = np.abs(px[:, 0] - expected) <= 1
    assert own.mean() > 0.5, own.mean()
    hair_greys = set(srgb8(1.0 - ao).tolist())
    shown = np.array([any(abs(int(g) - e) <= 1 for e in hair_greys) for g in px[:, 0]])
    assert shown.mean() > 0.95, shown.mean()


def _srgb_to_linear(g):
    s = np.asarray(g, dtype=np.float64) / 255.0
    return np.where(s <= 0.04045, s / 12.92, ((s + 0.055) / 1.055) ** 2.4)


def test_surfel_discs_cover_the_hair_and_show_its_ao(baked, baked_width, clump):
    (out, rep, img, _), (_, rep_w, img_w, _) = baked, baked_width
    assert rep["preview"][0]["discs"] == "surfel"
    surfel, width = _preview_stage(rep)["stats"], _preview_stage(rep_w)["stats"]
    # The same points and triangles, drawn bigger: the hair covers many more pixels.
    assert surfel["points"] == width["points"] and surfel["triangles"] == width["triangles"]
    assert 0 < width["hair_pixels"] and surfel["hair_pixels"] > 3 * width["hair_pixels"], (surfel, width)
    assert surfel["hair_pixels"] <= surfel["covered_pixels"]
    # The layer's area: the GI's discs are wider than the hair, else surfel discs would add nothing.
    stage = Usd.Stage.Open(str(out))
    prim = stage.GetPrimAtPath("/HairGI/World/Hair")
    p = np.asarray(UsdGeom.Points(prim).GetPointsAttr().Get(1.0), dtype=np.float64)
    ao = np.asarray(prim.GetAttribute("primvars:ao").Get(1.0), dtype=np.float64)
    area = np.asarray(prim.GetAttribute("primvars:hairgi:area").Get(1.0), dtype=np.float64)
    assert np.median(2 * np.sqrt(area / np.pi)) > 2 * 0.04
    # The hair region of the surfel picture: where it differs from the width picture, and under the points.
    h, w = img.shape[0], PANEL_W
    x, y = _project(p, _clip_from_world(Usd.Stage.Open(str(clump)), 1.0, (1920, 1080)), w, h)
    assert ((x >= 0) & (x < w) & (y >= 0) & (y < h)).all()
    xi, yi = np.floor(x).astype(int), np.floor(y).astype(int)
    region = (img[:, :PANEL_W] != img_w[:, :PANEL_W]).any(axis=2)
    region[yi, xi] = True
    # It is the hair the report counts (a pixel may by chance show the same grey in both)...
    assert 0.95 * surfel["hair_pixels"] <= region.sum() <= surfel["hair_pixels"], (region.sum(), surfel)
    grey = img[:, :PANEL_W][region]
    assert (grey[:, 0] == grey[:, 2]).all()
    shown = 1.0 - _srgb_to_linear(grey[:, 0])
    # ...its mean grey is the layer's mean hair ao (the outermost, more open hair is in front: a little lighter)...
    assert abs(shown.mean() - ao.mean()) < 0.08, (shown.mean(), ao.mean())
    # ...and tracks it across the picture: per 8 px tile, shown ao against the mean ao of the points there.
    ys, xs = np.nonzero(region)
    tile_px, tile_pt = (ys // 8) * 1000 + xs // 8, (yi // 8) * 1000 + xi // 8
    tiles = np.intersect1d(tile_px, tile_pt)
    a = np.array([shown[tile_px == t].mean() for t in tiles])
    b = np.array([ao[tile_pt == t].mean() for t in tiles])
    assert len(tiles) > 30 and b.std() > 0.05
    assert np.corrcoef(a, b)[0, 1] > 0.9, np.corrcoef(a, b)[0, 1]
    assert np.abs(a - b).mean() < 0.08, np.abs(a - b).mean()


def test_plane_is_darker_where_the_clump_occludes_it(baked, clump):
    out, rep, img, _ = baked
    h, w = img.shape[0], PANEL_W
    stage = Usd.Stage.Open(str(out))
    ground = stage.GetPrimAtPath("/World/Ground")
    verts = np.asarray(UsdGeom.Mesh(ground).GetPointsAttr().Get(1.0))
    ao = np.asarray(ground.GetAttribute("primvars:ao").Get(1.0))
    x, y = _project(verts, _clip_from_world(Usd.Stage.Open(str(clump)), 1.0, (1920, 1080)), w, h)
    r = np.hypot(verts[:, 0], verts[:, 2])
    ok = (x >= 1) & (x < w - 1) & (y >= 1) & (y < h - 1)
    # Pixel under the vertex, where the hair does not cover it: the plane's interpolated AO.
    xi, yi = np.floor(x).astype(int), np.floor(y).astype(int)
    grey = np.where(ok, img[np.clip(yi, 0, h - 1), np.clip(xi, 0, w - 1), 0], -1)
    near = ok & (r > 1.9) & (r < 2.6)
    far = ok & (r > 7.0)
    # The layer says so...
    assert ao[near].mean() > ao[far].mean() + 0.05, (ao[near].mean(), ao[far].mean())
    # ...and so does the picture.
    plane_near = near & (np.abs(grey - srgb8(1.0 - ao)) <= 8)
    plane_far = far & (np.abs(grey - srgb8(1.0 - ao)) <= 8)
    assert plane_near.sum() > 0.5 * near.sum() and plane_far.sum() > 0.8 * far.sum()
    assert grey[plane_near].mean() < grey[plane_far].mean() - 10, (grey[plane_near].mean(), grey[plane_far].mean())


def test_preview_is_deterministic_and_per_frame_with_a_pattern(clump, tmp_path):
    a = tmp_path / "a"
    b = tmp_path / "b"
    a.mkdir(), b.mkdir()
    bake_cli(clump, a, "--threads", "1", "--preview", a / "p.####.png", "--preview-width", "160")
    _, rep, _ = bake_cli(clump, b, "--threads", "2", "--preview", b / "p.####.png", "--preview-width", "160")
    assert sorted(f.name for f in a.glob("*.png")) == ["p.0001.png", "p.0002.png"]
    for name in ("p.0001.png", "p.0002.png"):
        assert (a / name).read_bytes() == (b / name).read_bytes()
    # The hair sways between the frames: the pictures differ; one indirect scale for both.
    assert (a / "p.0001.png").read_bytes() != (a / "p.0002.png").read_bytes()
    scales = {e["indirect_scale"] for e in rep["preview"]}
    assert len(scales) == 1 and scales.pop() > 0
    # Without a pattern: the first frame only.
    c = tmp_path / "c"
    c.mkdir()
    bake_cli(clump, c, "--preview", c / "one.png", "--preview-width", "160")
    assert [f.name for f in c.glob("*.png")] == ["one.png"]
    assert read_png(c / "one.png").tolist() == read_png(a / "p.0001.png").tolist()


def test_without_a_camera_the_hair_and_meshes_fill_the_panel(tmp_path):
    src = write_scene(tmp_path / "nocam.usda", camera=False, frames=(1,))
    _, rep, _ = bake_cli(src, tmp_path, "--preview", tmp_path / "p.png", "--preview-width", "200",
                         "--resolution", "400x300")
    img = read_png(tmp_path / "p.png")
    assert img.shape == (150, 400, 3)
    assert rep["preview"][0]["camera"].startswith("(fallback")
    fg = (img[:, :200] != BACKGROUND).any(axis=2)
    rows, cols = np.nonzero(fg)
    # What is drawn (the 24-unit plane and the clump on it) fills the panel along one axis, but for the 5 % margin,
    # and is centred on the other.
    fill_x, fill_y = (cols.max() - cols.min() + 1) / 200, (rows.max() - rows.min() + 1) / 150
    assert max(fill_x, fill_y) > 0.93, (fill_x, fill_y)
    assert abs((cols.max() + cols.min()) / 2 - 100) < 3 and abs((rows.max() + rows.min()) / 2 - 75) < 3
    # The clump stands on the plane's middle, seen from the front: hair pixels above the plane's centre.
    assert rep["frame_reports"][0]["stages"][-1]["stats"]["hair_pixels"] > 100


def test_exr_preview_has_the_layers(clump, tmp_path):
    _, rep, _ = bake_cli(clump, tmp_path, "--frames", "1", "--preview", tmp_path / "p.exr", "--preview-width", "64")
    data = (tmp_path / "p.exr").read_bytes()
    assert struct.unpack("<I", data[:4])[0] == 20000630  # OpenEXR magic
    header = data[8:4096]
    for name in (b"ao\0", b"indirect.R\0", b"indirect.G\0", b"indirect.B\0", b"R\0", b"A\0", b"Z\0", b"hair\0"):
        assert name in header, name
    assert rep["preview"][0]["indirect_scale"] is None


@pytest.mark.parametrize("args, message", [
    (("--preview", "{d}/p.jpg"), "must end in .png or .exr"),
    (("--preview", "{d}/missing/p.png"), "does not exist"),
    (("--preview", "{d}/p.png", "--no-gi"), "stages.gi"),
    (("--preview", "{d}/p.png", "--preview-width", "0"), "--preview-width"),
    (("--preview", "{d}/p.png", "--preview-discs", "sphere"), "--preview-discs"),
    (("--preview", "{d}/p.png", "--no-transfer"), "stages.transfer"),
])
def test_bad_preview_arguments_exit_2_before_any_work(clump, tmp_path, args, message):
    args = [a.format(d=tmp_path) for a in args]
    proc = run_cli("bake", clump, "--out", tmp_path / "o.usda", "--report", tmp_path / "r.json", "--no-progress", *args,
                   check=2)
    assert message in proc.stderr and "--preview" in proc.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_bake_api_checks_preview_discs_before_any_work(clump, tmp_path):
    from hairgi import run
    from hairgi.errors import InputError

    with pytest.raises(InputError, match="--preview-discs 'disc'"):
        run.bake(Usd.Stage.Open(str(clump)), str(tmp_path / "o.usda"), preview=str(tmp_path / "p.png"), preview_discs="disc")
    assert sorted(p.name for p in tmp_path.iterdir()) == []


# -- the default view: every curve as a ribbon shaded by the transfer stage's per-CV ao --

@pytest.fixture(scope="module")
def baked_curves(clump, tmp_path_factory):
    d = tmp_path_factory.mktemp("clump_out_curves")
    out, rep, proc = bake_cli(clump, d, "--frames", "1", "--preview", d / "p.png", "--preview-width", PANEL_W)
    return out, rep, read_png(d / "p.png"), proc


def test_curves_preview_draws_every_curve(baked_curves, baked_width):
    out, rep, img, _ = baked_curves
    assert img.shape == (PANEL_W * 9 // 16, 2 * PANEL_W, 3)
    assert rep["preview"][0]["hair"] == "curves"
    from test_report_schema import REPORT, _errors

    assert _errors(REPORT, rep) == []
    stats = _preview_stage(rep)["stats"]
    # All 300 curves, not the ~15 % baked; their ribbons cover more of the picture than the points' width discs.
    assert stats["curves"] == 300 and stats["points"] == 0 and stats["ribbon_pieces"] >= 300 * 7
    assert stats["hair_pixels"] > 2 * _preview_stage(baked_width[1])["stats"]["hair_pixels"], stats
    assert _preview_stage(rep)["n_out"] == stats["covered_pixels"]


def test_curves_preview_grey_follows_the_per_cv_ao(baked_curves, clump):
    out, rep, img, _ = baked_curves
    h, w = img.shape[0], PANEL_W
    stage = Usd.Stage.Open(str(out))
    hair = stage.GetPrimAtPath("/World/Hair")
    p = np.asarray(UsdGeom.BasisCurves(hair).GetPointsAttr().Get(1.0), dtype=np.float64)
    ao = np.asarray(hair.GetAttribute("primvars:ao").Get(1.0), dtype=np.float64)
    assert len(ao) == len(p) == 300 * 8 and ao.std() > 0.05
    x, y = _project(p, _clip_from_world(Usd.Stage.Open(str(clump)), 1.0, (1920, 1080)), w, h)
    xi, yi = np.floor(x).astype(int), np.floor(y).astype(int)
    ok = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
    grey = img[:, :PANEL_W]
    # Per 8 px tile: the picture's ao (grey, in linear light) against the mean ao of the CVs that project there.
    fg = (grey != BACKGROUND).any(axis=2) & (grey[..., 0] == grey[..., 2])
    shown = 1.0 - _srgb_to_linear(grey[..., 0])
    tile_pt = (yi[ok] // 8) * 1000 + xi[ok] // 8
    ys, xs = np.nonzero(fg)
    tile_px = (ys // 8) * 1000 + xs // 8
    tiles = [t for t in np.unique(tile_pt) if (tile_pt == t).sum() >= 5 and (tile_px == t).sum() >= 20]
    a = np.array([shown[ys[tile_px == t], xs[tile_px == t]].mean() for t in tiles])
    b = np.array([ao[ok][tile_pt == t].mean() for t in tiles])
    assert len(tiles) > 20 and b.std() > 0.03, (len(tiles), b.std())
    assert np.corrcoef(a, b)[0, 1] > 0.8, np.corrcoef(a, b)[0, 1]
    # The hair is grey (AO panel) and the indirect panel has colour where it
    # is bright enough to see (as in test_preview_is_written_and_decodes).
    ind = img[:, PANEL_W:][fg].astype(int)
    seen = ind.max(axis=1) >= 4
    assert seen.mean() > 0.03
    assert (ind[seen][:, 0] != ind[seen][:, 2]).mean() > 0.9


def test_a_groom_of_uniform_ao_is_one_grey_within_one_level(clump, tmp_path, monkeypatch):
    """The bake's results replaced by one ao on every CV and mesh vertex: the picture is that grey."""
    from hairgi import preview as preview_mod
    from hairgi import run

    real = preview_mod._core.render_preview
    level = 0.35

    def uniform(session, frame, result, *args):
        for h in result["hair"]:
            h["cv_ao"] = np.full_like(h["cv_ao"], level)
        for m in result["meshes"]:
            m["ao"] = np.full_like(m["ao"], level)
        return real(session, frame, result, *args)

    monkeypatch.setattr(preview_mod._core, "render_preview", uniform)
    run.bake(Usd.Stage.Open(str(clump)), str(tmp_path / "o.usda"), frames="1", preview=str(tmp_path / "p.png"),
             preview_width=PANEL_W)
    img = read_png(tmp_path / "p.png")[:, :PANEL_W].astype(np.int32)
    fg = (img != BACKGROUND).any(axis=2)
    grey = int(srgb8(1.0 - level))
    near = (np.abs(img - grey) <= 1).all(axis=2)
    # Hair over hair or over the plane, and the plane: that grey, within one level. Only where hair or
    # plane meets the background is a pixel a mix of the grey and the slate.
    assert fg.mean() > 0.3
    assert near[fg].mean() > 0.97, near[fg].mean()
    mixed = fg & ~near
    lo, hi = np.minimum(BACKGROUND, grey) - 1, np.maximum(BACKGROUND, grey) + 1
    assert ((img[mixed] >= lo) & (img[mixed] <= hi)).all()
