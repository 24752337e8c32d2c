"""The Blender side of the round trip (tests/test_blender_roundtrip.py, docs/blender.md).
Runs under Blender's Python (``.venv-blender/bin/python``, bpy from PyPI):

    blender_groom.py export OUT.usda [--units m|cm]
        A small groom as a Blender user makes one: new-style hair Curves on a head
        (a UV sphere, its hair 0.2 mm thick), a torso (a cylinder with 32-gon
        caps), a ground plane, a camera, a sun and a world with a Radiance .hdr
        sky; exported with Blender's own USD exporter (``bpy.ops.wm.usd_export``)
        in metres or in centimetres.
    blender_groom.py import LAYER.usda OUT.json
        Imports the baked layer (``bpy.ops.wm.usd_import``) and writes, per curves,
        mesh and point cloud object, whether ``ao`` / ``indirect`` arrived as
        point attributes and how far they are from the layer's values.
"""

from __future__ import annotations

import json
import math
import os
import sys


#: The hair's Principled BSDF base colour (the exporter's UsdPreviewSurface diffuseColor).
HAIR_COLOUR = (0.35, 0.2, 0.1)


def _sky_image(path):
    """A 32 x 16 lat-long sky: bright blue-white above the horizon, dark ground below."""
    import bpy

    w, h = 32, 16
    img = bpy.data.images.new("sky", w, h, float_buffer=True)
    px = []
    for row in range(h):  # Blender's rows run bottom up
        above = row >= h // 2
        rgb = (0.8, 0.9, 1.0) if above else (0.05, 0.04, 0.03)
        px.extend([*rgb, 1.0] * w)
    img.pixels = px
    img.filepath_raw = path
    img.file_format = "HDR"
    img.save()
    return path


def build_scene(work_dir):
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.frame_start = scene.frame_end = 1

    bpy.ops.mesh.primitive_plane_add(size=0.8, location=(0.0, 0.0, 0.0))
    bpy.context.object.name = "Ground"
    # The torso 1 cm above the ground and the head 2 cm above the torso: surfaces
    # that touch are a case of their own (docs/blender.md, "Surfaces that touch").
    bpy.ops.mesh.primitive_cylinder_add(vertices=32, radius=0.09, depth=0.25, location=(0.0, 0.0, 0.135))
    bpy.context.object.name = "Torso"
    bpy.ops.mesh.primitive_uv_sphere_add(segments=24, ring_count=12, radius=0.1, location=(0.0, 0.0, 0.38))
    head = bpy.context.object
    head.name = "Head"

    # New-style hair curves: 600 strands of 6 points on the upper half of the head,
    # 4 cm long, leaning out and down; radius 0.1 mm (widths 0.2 mm).
    curves = bpy.data.hair_curves.new("Groom")
    n_curves, n_pts = 600, 6
    curves.add_curves([n_pts] * n_curves)
    centre = (0.0, 0.0, 0.38)
    golden = math.pi * (3.0 - math.sqrt(5.0))
    pos = curves.attributes["position"].data
    radius = curves.attributes.new("radius", "FLOAT", "POINT")
    for i in range(n_curves):
        z = 1.0 - (i + 0.5) / n_curves * 0.9  # the upper part of the sphere
        r = math.sqrt(max(0.0, 1.0 - z * z))
        a = golden * i
        n = (r * math.cos(a), r * math.sin(a), z)
        for k in range(n_pts):
            t = k / (n_pts - 1)
            d = 0.1 + 0.04 * t
            droop = 0.02 * t * t
            p = (centre[0] + n[0] * d, centre[1] + n[1] * d, centre[2] + n[2] * d - droop)
            pos[i * n_pts + k].vector = p
            radius.data[i * n_pts + k].value = 1e-4
    groom = bpy.data.objects.new("Groom", curves)
    scene.collection.objects.link(groom)
    mat = bpy.data.materials.new("HairBrown")
    mat.use_nodes = True
    mat.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = HAIR_COLOUR + (1.0,)
    groom.data.materials.append(mat)

    bpy.ops.object.light_add(type="SUN", location=(0.3, -0.3, 1.0), rotation=(math.radians(35), 0.0, math.radians(30)))
    bpy.context.object.data.energy = 3.0
    bpy.ops.object.camera_add(location=(0.55, -0.55, 0.45), rotation=(math.radians(80), 0.0, math.radians(45)))
    scene.camera = bpy.context.object
    scene.render.resolution_x, scene.render.resolution_y = 640, 480

    world = bpy.data.worlds.new("World")
    scene.world = world
    world.use_nodes = True
    nt = world.node_tree
    env = nt.nodes.new("ShaderNodeTexEnvironment")
    env.image = bpy.data.images.load(_sky_image(os.path.join(work_dir, "sky.hdr")))
    nt.links.new(env.outputs["Color"], nt.nodes["Background"].inputs["Color"])
    nt.nodes["Background"].inputs["Strength"].default_value = 0.5


def export(out, units):
    import bpy

    work_dir = os.path.dirname(os.path.abspath(out))
    build_scene(work_dir)
    kwargs = dict(filepath=out, export_lights=True, export_cameras=True, export_curves=True,
                  export_materials=True, convert_world_material=True)
    if units == "cm":
        kwargs.update(convert_scene_units="CENTIMETERS")
    bpy.ops.wm.usd_export(**kwargs)
    print(json.dumps({"exported": out, "units": units, "blender": bpy.app.version_string}))


def _pxr_usd():
    """Blender's bundled USD Python bindings (inside the bpy package), as
    examples/render_cycles.py finds them."""
    import glob

    import bpy

    for site in glob.glob(os.path.join(bpy.utils.resource_path("LOCAL"), "python", "lib", "python3*", "site-packages")):
        if site not in sys.path:
            sys.path.append(site)
    from pxr import Usd

    return Usd


def import_back(layer, out_json):
    import bpy
    import numpy as np

    Usd = _pxr_usd()

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.usd_import(filepath=layer)
    stage = Usd.Stage.Open(layer)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    usd_type = {"CURVES": "BasisCurves", "MESH": "Mesh", "POINTCLOUD": "Points"}
    by_name = {}
    for prim in stage.Traverse():
        if prim.GetTypeName() in usd_type.values():
            by_name.setdefault((prim.GetTypeName(), prim.GetName()), prim)
    objects = []
    for ob in bpy.context.scene.objects:
        if ob.type not in ("CURVES", "MESH", "POINTCLOUD"):
            continue
        prim = by_name.get((usd_type[ob.type], ob.name.split(".")[0]))
        entry = {"object": ob.name, "type": ob.type, "prim": str(prim.GetPath()) if prim else None, "attributes": {}}
        ev = ob.evaluated_get(depsgraph)
        for name in ("ao", "indirect"):
            got = ev.data.attributes.get(name)
            attr = prim.GetAttribute(f"primvars:{name}") if prim else None
            ref = np.asarray(attr.Get(Usd.TimeCode(1.0)), dtype=np.float64) if attr and attr.HasValue() else None
            if got is None:
                entry["attributes"][name] = {"present": False, "in_layer": ref is not None}
                continue
            n = len(got.data)
            if got.data_type == "FLOAT":
                vals = np.zeros(n)
                got.data.foreach_get("value", vals)
            else:
                vals = np.zeros(n * 4)
                got.data.foreach_get("color", vals)
                vals = vals.reshape(-1, 4)[:, :3]
            info = {"present": True, "domain": got.domain, "n": n, "in_layer": ref is not None}
            if ref is not None and len(ref) == n:
                info["max_difference"] = float(np.abs(vals - ref.reshape(vals.shape)).max()) if n else 0.0
            entry["attributes"][name] = info
        objects.append(entry)
    with open(out_json, "w") as f:
        json.dump({"layer": layer, "objects": objects}, f, indent=1)


def main(argv):
    if argv[:1] == ["export"] and len(argv) >= 2:
        units = "m"
        if "--units" in argv:
            units = argv[argv.index("--units") + 1]
        export(os.path.abspath(argv[1]), units)
    elif argv[:1] == ["import"] and len(argv) == 3:
        import_back(os.path.abspath(argv[1]), argv[2])
    else:
        raise SystemExit(__doc__)


if __name__ == "__main__":
    main(sys.argv[1:])
