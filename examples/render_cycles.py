"""Render a hairgi bake in Blender's Cycles (CPU, headless), without and with the bake, side by side.

Run with the Python of the Blender venv (``make blender`` makes ``.venv-blender`` with the
``bpy`` package from PyPI; it cannot share ``.venv``: bpy 5.0 needs numpy < 2)::

    .venv-blender/bin/python examples/render_cycles.py out/groom_gi.usdc --out docs/cycles.png

The bake's output layer sublayers the scene, so opening it opens both. The script:

1. imports it with Blender's own USD importer at ``--frame`` (the first frame of the
   stage by default) and checks, on the evaluated geometry, that the transfer stage's
   ``primvars:ao`` / ``primvars:indirect`` arrived as point attributes ``ao`` /
   ``indirect`` on every hair ``BasisCurves`` and mesh, equal to what USD (Blender's
   bundled ``pxr``) reads at that frame. Where one did not arrive, it writes the
   attribute itself from the USD values and says so (``carried``) — with bpy 5.0.1
   both arrive, on curves and meshes (``docs/pipeline.md``);
2. hides the ``/HairGI`` points (not rendered: the curves carry the results);
3. gives the hair and each mesh a Cycles material: diffuse of colour
   ``albedo * (1 - ao)`` plus an emission ``albedo * indirect`` (``indirect`` is
   irradiance / pi of a white receiver: times the albedo is the bounced light
   leaving the surface), ``ao`` and ``indirect`` read by Attribute nodes from the
   per-CV / per-vertex attributes. ``albedo`` is the bound UsdPreviewSurface's
   ``diffuseColor`` as Blender imported it. Without the bake: the same material
   with ``ao = 0`` and ``indirect = 0``;
4. lights with the imported key light plus a world of the DomeLight's colour ×
   intensity, direct lighting only (Cycles' bounces off: the bake is the indirect),
   and renders both from the scene camera; writes them side by side (without | with)
   as one PNG, atomically.

``--passes DIR`` also writes, for tests, ``without.npy``, ``with.npy`` (linear RGB
renders), ``ao.npy`` (the ``ao`` attribute as Cycles interpolates it on screen, an
emission pass) and ``hair.npy`` (1 where the hair covers the pixel).
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys
import tempfile
import time


def _pxr():
    """Blender's bundled USD Python bindings (inside the bpy package)."""
    import bpy

    site = glob.glob(os.path.join(bpy.utils.resource_path("LOCAL"), "python", "lib", "python3*", "site-packages"))
    for s in site:
        if s not in sys.path:
            sys.path.append(s)
    from pxr import Usd, UsdGeom, UsdLux  # noqa: F401

    return Usd, UsdGeom, UsdLux


def open_layer(path, frame=None):
    """The layer's absolute path, its stage (Blender's bundled USD), and the
    frame to use: ``frame``, else the stage's start time code (1 when it
    has none)."""
    Usd = _pxr()[0]
    layer = os.path.abspath(path)
    stage = Usd.Stage.Open(layer)
    if not stage:
        raise SystemExit(f"{layer}: cannot be opened as a USD stage")
    if frame is None:
        frame = stage.GetStartTimeCode() if stage.HasAuthoredMetadata("startTimeCode") else 1.0
    return layer, stage, frame


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("layer", help="the bake's output layer (it sublayers the scene)")
    p.add_argument("--out", required=True, help="PNG: without the bake | with the bake")
    p.add_argument("--frame", type=float, help="frame to render (default: the stage's startTimeCode, else 1)")
    p.add_argument("--width", type=int, default=480, help="width of each half, pixels (default: 480)")
    p.add_argument("--height", type=int, help="height (default: the camera's aspect, from the render settings)")
    p.add_argument("--samples", type=int, default=32, help="Cycles samples per pixel (default: 32)")
    p.add_argument("--threads", type=int, default=0, help="render threads, 0 = all cores (default: 0)")
    p.add_argument("--no-indirect", action="store_true", help="the shader with the bake leaves indirect out: diffuse times (1 - ao) only")
    p.add_argument("--ao-panel", action="store_true", help="a third panel: the ambient occlusion component alone, white times "
                   "(1 - ao), unlit (the poster's figure 1b)")
    p.add_argument("--passes", metavar="DIR", help="also write without/with/ao/hair .npy arrays there (for tests)")
    return p.parse_args(argv)


def _prim_of(stage, ob, kinds):
    """The USD prim an imported object came from: by name among prims of the kinds."""
    for prim in stage.Traverse():
        if prim.GetTypeName() in kinds and prim.GetName() == ob.name.split(".")[0] and not str(prim.GetPath()).startswith("/HairGI"):
            return prim
    return None


def check_attributes(stage, time_code, objects):
    """Compares the evaluated ``ao`` / ``indirect`` attributes with USD; writes missing ones. Returns a report."""
    import bpy
    import numpy as np

    depsgraph = bpy.context.evaluated_depsgraph_get()
    report = []
    for ob in objects:
        prim = _prim_of(stage, ob, ("BasisCurves", "Mesh"))
        if prim is None:
            continue
        for name, kind in (("ao", "FLOAT"), ("indirect", "FLOAT_COLOR")):
            attr = prim.GetAttribute(f"primvars:{name}")
            if not attr or not attr.HasValue():
                report.append({"object": ob.name, "prim": str(prim.GetPath()), "primvar": name, "status": "not in the layer"})
                continue
            ref = np.asarray(attr.Get(time_code), dtype=np.float64)
            ev = ob.evaluated_get(depsgraph)
            got = ev.data.attributes.get(name)
            entry = {"object": ob.name, "prim": str(prim.GetPath()), "primvar": name, "type": ob.type}
            if got is not None and got.domain == "POINT" and len(got.data) == len(ref):
                if kind == "FLOAT":
                    vals = np.zeros(len(got.data))
                    got.data.foreach_get("value", vals)
                else:
                    vals = np.zeros(len(got.data) * 4)
                    got.data.foreach_get("color", vals)
                    vals = vals.reshape(-1, 4)[:, :3]
                err = float(np.abs(vals - ref).max()) if len(ref) else 0.0
                if err <= 1e-6:
                    report.append({**entry, "status": "imported", "max_difference": err})
                    continue
                entry["max_difference"] = err
            # Not carried across (or not as USD has it): write it from the USD values ourselves.
            data = ob.data
            if data.attributes.get(name) is not None:
                data.attributes.remove(data.attributes[name])
            new = data.attributes.new(name, kind, "POINT")
            if kind == "FLOAT":
                new.data.foreach_set("value", ref.astype(np.float32).ravel())
            else:
                rgba = np.ones((len(ref), 4), dtype=np.float32)
                rgba[:, :3] = ref
                new.data.foreach_set("color", rgba.ravel())
            # A cache modifier would read the geometry again and drop what was written: freeze at this frame.
            for m in [m for m in ob.modifiers if m.type == "MESH_SEQUENCE_CACHE"]:
                ob.modifiers.remove(m)
            report.append({**entry, "status": "carried by this script from USD"})
    return report


def _albedo(prim, time_code):
    """The bound UsdPreviewSurface's ``diffuseColor`` (read with USD: Blender 5.0 binds no material to
    imported curves), else the prim's constant ``displayColor``, else 0.5 grey."""
    from pxr import UsdGeom, UsdShade

    material, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()
    if material:
        shader = material.ComputeSurfaceSource()[0]
        if shader:
            value = shader.GetInput("diffuseColor")
            if value and value.Get(time_code) is not None:
                return tuple(float(c) for c in value.Get(time_code))
    color = UsdGeom.Gprim(prim).GetDisplayColorAttr().Get(time_code)
    if color is not None and len(color) == 1:
        return tuple(float(c) for c in color[0])
    return (0.5, 0.5, 0.5)


def baked_material(name, albedo, use_bake, indirect=True):
    """Diffuse ``albedo * (1 - ao)`` + emission ``albedo * indirect`` (with the bake; without ``indirect``,
    the diffuse alone), or plain diffuse ``albedo``."""
    import bpy

    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    nt = mat.node_tree
    nt.nodes.clear()
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    diffuse = nt.nodes.new("ShaderNodeBsdfDiffuse")
    diffuse.inputs["Color"].default_value = (*albedo, 1.0)
    if not use_bake:
        nt.links.new(diffuse.outputs["BSDF"], out.inputs["Surface"])
        return mat
    ao = nt.nodes.new("ShaderNodeAttribute")
    ao.attribute_type = "GEOMETRY"
    ao.attribute_name = "ao"
    open_ = nt.nodes.new("ShaderNodeMath")
    open_.operation = "SUBTRACT"
    open_.inputs[0].default_value = 1.0
    nt.links.new(ao.outputs["Fac"], open_.inputs[1])
    shade = nt.nodes.new("ShaderNodeVectorMath")
    shade.operation = "SCALE"
    shade.inputs[0].default_value = albedo
    nt.links.new(open_.outputs["Value"], shade.inputs["Scale"])
    nt.links.new(shade.outputs["Vector"], diffuse.inputs["Color"])
    if not indirect:
        nt.links.new(diffuse.outputs["BSDF"], out.inputs["Surface"])
        return mat
    ind = nt.nodes.new("ShaderNodeAttribute")
    ind.attribute_type = "GEOMETRY"
    ind.attribute_name = "indirect"
    bounce = nt.nodes.new("ShaderNodeVectorMath")
    bounce.operation = "MULTIPLY"
    bounce.inputs[1].default_value = albedo
    nt.links.new(ind.outputs["Color"], bounce.inputs[0])
    emit = nt.nodes.new("ShaderNodeEmission")
    emit.inputs["Strength"].default_value = 1.0
    nt.links.new(bounce.outputs["Vector"], emit.inputs["Color"])
    add = nt.nodes.new("ShaderNodeAddShader")
    nt.links.new(diffuse.outputs["BSDF"], add.inputs[0])
    nt.links.new(emit.outputs["Emission"], add.inputs[1])
    nt.links.new(add.outputs["Shader"], out.inputs["Surface"])
    return mat


def ao_component_material(name):
    """Emission of white times ``1 - ao``: the ambient occlusion component alone, unlit."""
    import bpy

    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    nt = mat.node_tree
    nt.nodes.clear()
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    ao = nt.nodes.new("ShaderNodeAttribute")
    ao.attribute_type = "GEOMETRY"
    ao.attribute_name = "ao"
    open_ = nt.nodes.new("ShaderNodeMath")
    open_.operation = "SUBTRACT"
    open_.inputs[0].default_value = 1.0
    nt.links.new(ao.outputs["Fac"], open_.inputs[1])
    emit = nt.nodes.new("ShaderNodeEmission")
    nt.links.new(open_.outputs["Value"], emit.inputs["Strength"])
    emit.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
    nt.links.new(emit.outputs["Emission"], out.inputs["Surface"])
    return mat


def pass_material(name, is_hair):
    """Emission (ao, 1, 0) on the hair, (0, 0, 1) elsewhere: the ao Cycles interpolates, and a hair mask."""
    import bpy

    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    nt = mat.node_tree
    nt.nodes.clear()
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    emit = nt.nodes.new("ShaderNodeEmission")
    if is_hair:
        ao = nt.nodes.new("ShaderNodeAttribute")
        ao.attribute_type = "GEOMETRY"
        ao.attribute_name = "ao"
        comb = nt.nodes.new("ShaderNodeCombineColor")
        nt.links.new(ao.outputs["Fac"], comb.inputs[0])
        comb.inputs[1].default_value = 1.0
        comb.inputs[2].default_value = 0.0
        nt.links.new(comb.outputs["Color"], emit.inputs["Color"])
    else:
        emit.inputs["Color"].default_value = (0.0, 0.0, 1.0, 1.0)
    nt.links.new(emit.outputs["Emission"], out.inputs["Surface"])
    return mat


def _assign(ob, mat):
    ob.data.materials.clear()
    ob.data.materials.append(mat)


def _render_to_array(path_exr):
    """Renders the scene to a float EXR and returns its pixels, (h, w, 4), top row first."""
    import bpy
    import numpy as np

    scene = bpy.context.scene
    scene.render.filepath = path_exr
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.image_settings.color_depth = "32"
    bpy.ops.render.render(write_still=True)
    img = bpy.data.images.load(path_exr)
    w, h = img.size
    px = np.zeros(w * h * 4, dtype=np.float32)
    img.pixels.foreach_get(px)
    bpy.data.images.remove(img)
    return px.reshape(h, w, 4)[::-1].copy()


def _linear_to_srgb8(x):
    import numpy as np

    c = np.clip(x, 0.0, 1.0)
    s = np.where(c <= 0.0031308, 12.92 * c, 1.055 * np.power(c, 1 / 2.4) - 0.055)
    return np.floor(s * 255 + 0.5).astype(np.uint8)


def write_png(path, rgb8):
    """An 8-bit RGB PNG (zlib only), written atomically."""
    import struct
    import zlib

    h, w, _ = rgb8.shape
    raw = b"".join(b"\0" + rgb8[y].tobytes() for y in range(h))

    def chunk(kind, body):
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    data = (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"sRGB", b"\0") + chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b""))
    tmp = f"{path}.tmp-{os.getpid()}"
    try:
        with open(tmp, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def main(argv=None):
    args = parse_args(argv)
    t0 = time.perf_counter()
    import bpy
    import numpy as np

    Usd, UsdGeom, UsdLux = _pxr()
    layer, stage, frame = open_layer(args.layer, args.frame)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.usd_import(filepath=layer)
    scene = bpy.context.scene
    scene.frame_set(int(round(frame)))
    # The baked points are for looking up; the curves carry the results.
    objects = [ob for ob in scene.objects if ob.type in ("CURVES", "MESH")]
    for ob in scene.objects:
        if ob.type == "POINTCLOUD":
            ob.hide_render = True
    report = check_attributes(stage, Usd.TimeCode(frame), objects)

    # Light: the imported key light and a world of the dome's colour x intensity; direct light only.
    dome = next((p for p in stage.Traverse() if p.IsA(UsdLux.DomeLight)), None)
    world = bpy.data.worlds.new("Dome")
    world.use_nodes = True
    bg = world.node_tree.nodes["Background"]
    # The camera sees a dark slate (the preview's background); everything else is lit by the dome.
    backdrop = world.node_tree.nodes.new("ShaderNodeBackground")
    backdrop.inputs["Color"].default_value = (0.027, 0.031, 0.042, 1.0)
    path = world.node_tree.nodes.new("ShaderNodeLightPath")
    mix = world.node_tree.nodes.new("ShaderNodeMixShader")
    world.node_tree.links.new(path.outputs["Is Camera Ray"], mix.inputs["Fac"])
    world.node_tree.links.new(bg.outputs["Background"], mix.inputs[1])
    world.node_tree.links.new(backdrop.outputs["Background"], mix.inputs[2])
    world.node_tree.links.new(mix.outputs["Shader"], world.node_tree.nodes["World Output"].inputs["Surface"])
    if dome is not None:
        light = UsdLux.DomeLight(dome)
        c = light.GetColorAttr().Get(frame) or (1.0, 1.0, 1.0)
        k = (light.GetIntensityAttr().Get(frame) or 1.0) * 2.0 ** (light.GetExposureAttr().Get(frame) or 0.0)
        bg.inputs["Color"].default_value = (c[0], c[1], c[2], 1.0)
        bg.inputs["Strength"].default_value = float(k)
    else:
        bg.inputs["Strength"].default_value = 0.0
    scene.world = world
    cams = [ob for ob in scene.objects if ob.type == "CAMERA"]
    if not cams:
        raise SystemExit(f"{layer}: no camera to render from")
    scene.camera = cams[0]
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = args.samples
    scene.cycles.use_adaptive_sampling = False
    scene.cycles.use_denoising = False
    scene.cycles.seed = 0
    scene.cycles.max_bounces = 0  # direct light only: the bake is the indirect part
    scene.render.threads_mode = "FIXED" if args.threads else "AUTO"
    if args.threads:
        scene.render.threads = args.threads
    res = scene.render
    aspect = res.resolution_y / res.resolution_x if res.resolution_x else 9 / 16
    res.resolution_x = args.width
    res.resolution_y = args.height or max(1, round(args.width * aspect))
    res.resolution_percentage = 100
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"

    hair = [ob for ob in objects if ob.type == "CURVES"]
    albedo = {}
    for ob in objects:
        prim = _prim_of(stage, ob, ("BasisCurves", "Mesh"))
        albedo[ob.name] = _albedo(prim, Usd.TimeCode(frame)) if prim is not None else (0.5, 0.5, 0.5)
    renders = {}
    with tempfile.TemporaryDirectory() as tmp:
        for use_bake in (False, True):
            for ob in objects:
                _assign(ob, baked_material(f"{ob.name}.{'with' if use_bake else 'without'}_bake", albedo[ob.name], use_bake,
                                           indirect=not args.no_indirect))
            t = time.perf_counter()
            renders["with" if use_bake else "without"] = _render_to_array(os.path.join(tmp, f"{use_bake}.exr"))
            print(f"render_cycles: {'with' if use_bake else 'without'} the bake, {res.resolution_x} x {res.resolution_y}, "
                  f"{args.samples} samples: {time.perf_counter() - t:.1f} s")
        if args.ao_panel:
            for ob in objects:
                _assign(ob, ao_component_material(f"{ob.name}.ao"))
            t = time.perf_counter()
            renders["ao"] = _render_to_array(os.path.join(tmp, "ao.exr"))
            print(f"render_cycles: ao component, {time.perf_counter() - t:.1f} s")
        if args.passes:
            for ob in objects:
                _assign(ob, pass_material(f"{ob.name}.pass", ob in hair))
            film = scene.render.film_transparent
            scene.render.film_transparent = True
            world_strength = bg.inputs["Strength"].default_value
            bg.inputs["Strength"].default_value = 0.0
            ao_pass = _render_to_array(os.path.join(tmp, "pass.exr"))
            scene.render.film_transparent = film
            bg.inputs["Strength"].default_value = world_strength
    panels = [renders["without"][..., :3], renders["with"][..., :3]] + ([renders["ao"][..., :3]] if args.ao_panel else [])
    side = np.concatenate(panels, axis=1)
    write_png(os.path.abspath(args.out), _linear_to_srgb8(side))
    if args.passes:
        os.makedirs(args.passes, exist_ok=True)
        # A pixel fully on hair has G = 1 (its alpha 1); R is then the ao there.
        arrays = {"without": renders["without"][..., :3], "with": renders["with"][..., :3],
                  "hair": ((ao_pass[..., 1] > 0.999) & (ao_pass[..., 3] > 0.999)).astype(np.float32), "ao": ao_pass[..., 0]}
        for name, array in arrays.items():
            path = os.path.join(args.passes, f"{name}.npy")
            tmp = f"{path}.tmp-{os.getpid()}.npy"
            np.save(tmp, array)
            os.replace(tmp, path)
    summary = {"out": os.path.abspath(args.out), "frame": frame, "width": res.resolution_x, "height": res.resolution_y,
               "samples": args.samples, "indirect": not args.no_indirect, "panels": ["without", "with"] + (["ao"] if args.ao_panel else []),
               "seconds": round(time.perf_counter() - t0, 2), "attributes": report,
               "blender": bpy.app.version_string}
    print(json.dumps(summary, indent=1))
    return summary


if __name__ == "__main__":
    main()
