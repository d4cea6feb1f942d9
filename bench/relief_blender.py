"""Blender side of ``bench/relief.py``: render a mesh from given cameras, NeRF-synthetic style.

    blender -b --factory-startup --python bench/relief_blender.py -- JOB.json

``JOB.json``: ``mesh`` (binary PLY of triangles, as ``relief_scene.write_ply`` writes it),
``out`` (folder), ``cameras`` (``{split: [[x, y, z], ...]}``, centres looking at the origin
with +Z up), ``sun`` (unit vector towards the sun), ``camera_angle_x``, ``size`` (pixels,
square) and ``samples`` (Cycles). Writes ``out/SPLIT/r_NNN.png`` (RGBA, straight alpha,
transparent background) and ``out/transforms_SPLIT.json`` whose ``transform_matrix`` is the
Blender camera's ``matrix_world``: camera-to-world with OpenGL camera axes, what
NeRF-synthetic holds.

Only ``bpy`` and the standard library: Debian's Blender runs the system Python, which has no
numpy. Scene: Cycles on the CPU (headless, no OpenGL needed), no denoiser, a diffuse
Principled BSDF with a noise albedo (photometric cues everywhere, independent of the relief),
smooth shading, a uniform sky (0.55, 0.6, 0.7) x 0.4 and one sun (strength 2, 2 degrees),
the same in every view; "Standard" view transform.
"""

from __future__ import annotations

import json
import math
import struct
import sys
import time
from pathlib import Path

import bpy
from mathutils import Vector


def read_ply(path: Path) -> tuple[list, list]:
    """Vertices and triangles of a binary little-endian PLY of float xyz and uchar-int lists."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode().split("\n")
    nv = int(next(x for x in header if x.startswith("element vertex")).split()[-1])
    nf = int(next(x for x in header if x.startswith("element face")).split()[-1])
    vend = end + 12 * nv
    verts = list(struct.iter_unpack("<3f", data[end:vend]))
    faces = [f[1:] for f in struct.iter_unpack("<B3i", data[vend : vend + 13 * nf])]
    return verts, faces


def build_scene(mesh_path: Path, to_sun: list, angle_x: float, size: int, samples: int):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    verts, faces = read_ply(mesh_path)
    mesh = bpy.data.meshes.new("relief")
    mesh.from_pydata(verts, [], faces)
    mesh.update()
    mesh.polygons.foreach_set("use_smooth", [True] * len(mesh.polygons))
    obj = bpy.data.objects.new("relief", mesh)
    scene.collection.objects.link(obj)

    mat = bpy.data.materials.new("relief")
    mat.use_nodes = True
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    bsdf = nodes["Principled BSDF"]
    bsdf.inputs["Roughness"].default_value = 0.8
    bsdf.inputs["Specular"].default_value = 0.2
    coord = nodes.new("ShaderNodeTexCoord")
    noise = nodes.new("ShaderNodeTexNoise")
    noise.inputs["Scale"].default_value = 3.0
    noise.inputs["Detail"].default_value = 4.0
    ramp = nodes.new("ShaderNodeValToRGB")
    ramp.color_ramp.elements[0].color = (0.75, 0.35, 0.15, 1)
    ramp.color_ramp.elements[1].color = (0.2, 0.45, 0.75, 1)
    # Noise values gather around 0.5: the ramp spans their middle for contrast.
    ramp.color_ramp.elements[0].position = 0.35
    ramp.color_ramp.elements[1].position = 0.65
    ramp.color_ramp.elements.new(0.5).color = (0.85, 0.8, 0.55, 1)
    links.new(coord.outputs["Object"], noise.inputs["Vector"])
    links.new(noise.outputs["Fac"], ramp.inputs["Fac"])
    links.new(ramp.outputs["Color"], bsdf.inputs["Base Color"])
    mesh.materials.append(mat)

    world = bpy.data.worlds.new("world")
    world.use_nodes = True
    bg = world.node_tree.nodes["Background"]
    bg.inputs["Color"].default_value = (0.55, 0.6, 0.7, 1)
    bg.inputs["Strength"].default_value = 0.4
    scene.world = world
    sun_data = bpy.data.lights.new("sun", "SUN")
    sun_data.energy = 2.0
    sun_data.angle = math.radians(2.0)
    sun = bpy.data.objects.new("sun", sun_data)
    scene.collection.objects.link(sun)
    sun.rotation_euler = Vector(to_sun).to_track_quat("Z", "Y").to_euler()  # it shines along -Z

    cam_data = bpy.data.cameras.new("camera")
    cam_data.sensor_fit = "HORIZONTAL"
    cam_data.angle = angle_x
    cam = bpy.data.objects.new("camera", cam_data)
    scene.collection.objects.link(cam)
    scene.camera = cam

    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = samples
    scene.cycles.use_denoising = False
    scene.cycles.seed = 0
    scene.cycles.max_bounces = 4
    scene.render.threads_mode = "FIXED"
    scene.render.threads = 2
    scene.render.use_persistent_data = True
    scene.render.film_transparent = True
    scene.render.resolution_x = scene.render.resolution_y = size
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = "PNG"
    scene.render.image_settings.color_mode = "RGBA"
    scene.render.image_settings.color_depth = "8"
    scene.view_settings.view_transform = "Standard"
    return scene, cam


def main() -> None:
    job = json.loads(Path(sys.argv[sys.argv.index("--") + 1]).read_text())
    out = Path(job["out"])
    t0 = time.perf_counter()
    scene, cam = build_scene(
        Path(job["mesh"]), job["sun"], job["camera_angle_x"], job["size"], job["samples"]
    )
    for split, centres in job["cameras"].items():
        frames = []
        for i, centre in enumerate(centres):
            cam.location = Vector(centre)
            cam.rotation_euler = (-Vector(centre)).to_track_quat("-Z", "Y").to_euler()
            bpy.context.view_layer.update()
            name = f"{split}/r_{i:03d}.png"
            scene.render.filepath = str(out / name)
            bpy.ops.render.render(write_still=True)
            frames.append(
                {"file_path": name, "transform_matrix": [list(r) for r in cam.matrix_world]}
            )
        doc = {"camera_angle_x": job["camera_angle_x"], "frames": frames}
        (out / f"transforms_{split}.json").write_text(json.dumps(doc, indent=1))
    (out / "render.json").write_text(
        json.dumps({"blender": bpy.app.version_string, "render_s": time.perf_counter() - t0})
    )


main()
