"""Small scenes as a DCC exports them (tests/test_dcc_input.py): a tuft of hair on
a ground plane, in centimetres or metres, Y-up or Z-up, with or without widths,
a bound material, a dome light with a texture, a distant light.

Every length is given in centimetres and converted with ``metres_per_unit``, so
the same scene in two unit systems differs by its numbers only.
"""

from __future__ import annotations

import struct

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdShade, Vt


def write_rgbe(path, texels):
    """A Radiance RGBE file, flat scanlines (a test's own writer: hairgi reads
    them with the ``image`` crate). ``texels``: float (H, W, 3), top row first;
    W < 8, so a reader must take the scanlines flat."""
    texels = np.asarray(texels, dtype=np.float64)
    h, w, _ = texels.shape
    assert w < 8
    out = bytearray(b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n" + f"-Y {h} +X {w}\n".encode())
    for rgb in texels.reshape(-1, 3):
        m = float(rgb.max())
        if m < 1e-32:
            out += b"\0\0\0\0"
            continue
        mant, exp = np.frexp(m)
        scale = mant * 256.0 / m
        out += struct.pack("4B", *(int(c * scale) for c in rgb), int(exp) + 128)
    with open(path, "wb") as f:
        f.write(bytes(out))


def tuft(path, *, metres_per_unit=0.01, up="Y", widths=True, n_side=12, hair_material=None,
         dome=None, dome_texture=None, pole_axis=None, dome_rotate_x=None, distant=True,
         ngon=None, fan_caps=False, catmull_clark=False, subdivision_authored=True, seed=3):
    """Writes the scene to ``path`` and returns it.

    ``n_side`` x ``n_side`` linear curves 4 cm tall, 0.4 cm apart, standing on a
    16 cm ground plane (``up`` the stage's up axis); ``widths``: 0.02 cm hair,
    else none authored (particle hair). ``hair_material``: an RGB diffuseColor
    bound to the curves. ``dome``: None, ``"DomeLight"`` or ``"DomeLight_1"``,
    with ``dome_texture`` (a path), ``pole_axis`` (DomeLight_1) and
    ``dome_rotate_x`` (degrees). ``ngon``: a cylinder of that many sides beside
    the hair, its caps one ``ngon``-gon each (``fan_caps``: each cap as the fan of
    triangles from its first corner a plain triangulation makes).
    """
    s = 0.01 / metres_per_unit  # scene units per centimetre
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageMetersPerUnit(stage, metres_per_unit)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z if up == "Z" else UsdGeom.Tokens.y)
    stage.SetDefaultPrim(UsdGeom.Xform.Define(stage, "/World").GetPrim())

    def to_stage(p):
        """(x, height, depth) in cm, Y-up, to the stage's axes and units."""
        p = np.asarray(p, dtype=np.float64) * s
        if up == "Z":
            p = np.stack([p[..., 0], -p[..., 2], p[..., 1]], axis=-1)
        return p

    rng = np.random.default_rng(seed)
    counts, pts = [], []
    for i in range(n_side):
        for j in range(n_side):
            x, z = (i - (n_side - 1) / 2) * 0.4, (j - (n_side - 1) / 2) * 0.4
            lean = rng.normal(0.0, 0.15, 2)
            for k in range(6):
                t = k / 5
                pts.append([x + lean[0] * t * t, 0.02 + 4.0 * t, z + lean[1] * t * t])
            counts.append(6)
    hair = UsdGeom.BasisCurves.Define(stage, "/World/Hair")
    hair.CreateTypeAttr(UsdGeom.Tokens.linear)
    hair.CreateCurveVertexCountsAttr(Vt.IntArray(counts))
    hair.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(to_stage(pts).astype(np.float32)))
    if widths:
        hair.CreateWidthsAttr(Vt.FloatArray([0.02 * s]))
        hair.SetWidthsInterpolation(UsdGeom.Tokens.constant)
    if hair_material is not None:
        mat = UsdShade.Material.Define(stage, "/World/Looks/HairMat")
        shader = UsdShade.Shader.Define(stage, "/World/Looks/HairMat/Principled")
        shader.CreateIdAttr("UsdPreviewSurface")
        shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*hair_material))
        mat.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
        UsdShade.MaterialBindingAPI.Apply(hair.GetPrim()).Bind(mat)

    def mesh(name, points, counts, indices, color):
        m = UsdGeom.Mesh.Define(stage, name)
        if subdivision_authored:
            m.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.catmullClark if catmull_clark else UsdGeom.Tokens.none)
        m.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(to_stage(points).astype(np.float32)))
        m.CreateFaceVertexCountsAttr(Vt.IntArray(counts))
        m.CreateFaceVertexIndicesAttr(Vt.IntArray(indices))
        m.CreateDisplayColorAttr(Vt.Vec3fArray([Gf.Vec3f(*color)]))
        return m

    # The ground: 8 x 8 quads, 16 cm across, facing up.
    n = 8
    grid = [[-8 + 16 * i / n, 0.0, -8 + 16 * j / n] for i in range(n + 1) for j in range(n + 1)]
    quads = []
    for i in range(n):
        for j in range(n):
            a = i * (n + 1) + j
            quads += [a, a + 1, a + n + 2, a + n + 1]
    mesh("/World/Ground", grid, [4] * (n * n), quads, (0.5, 0.5, 0.5))

    if ngon:
        # A cylinder (radius 1.5 cm, 3 cm tall, 1 cm above the ground) beside the
        # tuft: ngon quads round it and one ngon-gon cap at each end.
        cx, cz, r, hgt = 5.0, 0.0, 1.5, 3.0
        ring = [[cx + r * np.cos(2 * np.pi * k / ngon), y, cz + r * np.sin(2 * np.pi * k / ngon)]
                for y in (1.0, 1.0 + hgt) for k in range(ngon)]
        counts_c, idx = [], []
        for k in range(ngon):
            k1 = (k + 1) % ngon
            counts_c.append(4)
            idx += [k, k + ngon, k1 + ngon, k1]  # outward (right-handed)
        caps = [list(range(2 * ngon - 1, ngon - 1, -1)),  # top, facing +Y (angle decreasing)
                list(range(ngon))]  # bottom, facing -Y
        for cap in caps:
            if fan_caps:
                for k in range(1, ngon - 1):
                    counts_c.append(3)
                    idx += [cap[0], cap[k], cap[k + 1]]
            else:
                counts_c.append(ngon)
                idx += cap
        mesh("/World/Torso", ring, counts_c, idx, (0.6, 0.5, 0.4))

    if distant:
        light = UsdLux.DistantLight.Define(stage, "/World/Sun")
        light.CreateIntensityAttr(2.0)
        xf = UsdGeom.Xformable(light)
        # Down onto the ground, tilted: Y-up -60 degrees about X; Z-up the same light.
        if up == "Z":
            xf.AddRotateXOp().Set(30.0)
        else:
            xf.AddRotateXOp().Set(-60.0)
    if dome is not None:
        light = (UsdLux.DomeLight_1 if dome == "DomeLight_1" else UsdLux.DomeLight).Define(stage, "/World/Sky")
        if dome_texture is not None:
            light.CreateTextureFileAttr(Sdf.AssetPath(str(dome_texture)))
            light.CreateTextureFormatAttr(UsdLux.Tokens.latlong)
        if pole_axis is not None:
            light.GetPrim().CreateAttribute("poleAxis", Sdf.ValueTypeNames.Token, variability=Sdf.VariabilityUniform).Set(pole_axis)
        if dome_rotate_x is not None:
            UsdGeom.Xformable(light).AddRotateXOp().Set(dome_rotate_x)
    stage.GetRootLayer().Save()
    return path
