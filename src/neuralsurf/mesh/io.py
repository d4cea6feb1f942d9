"""Reading and writing meshes: PLY (binary, own writer), OBJ and GLB (trimesh); atomic saves.

What each format carries: PLY vertex colours; OBJ vertex colours, or a UV texture as
``NAME.obj`` + ``NAME.mtl`` + ``NAME.png`` side by side; GLB vertex colours, or a UV texture
embedded in the one file (an unlit material: the texture is the surface's appearance as
photographed, its lighting included, so a viewer must not light it again).
"""

from __future__ import annotations

import io
import json
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from PIL import Image

from neuralsurf.atomic import atomic_write
from neuralsurf.errors import NeuralsurfError, where
from neuralsurf.mesh.extract import Mesh
from neuralsurf.mesh.texture import TexturedMesh

SAVE_SUFFIXES = (".ply", ".obj", ".glb")
LOAD_SUFFIXES = (".ply", ".obj", ".glb", ".gltf", ".off", ".stl")


@dataclass
class PointCloud:
    """Points without faces (e.g. a scanned ground truth). points: (P, 3) float64."""

    points: np.ndarray

    def __post_init__(self) -> None:
        self.points = np.asarray(self.points, dtype=np.float64).reshape(-1, 3)


def ply_bytes(mesh: Mesh) -> bytes:
    """Binary little-endian PLY: float32 xyz, uchar rgb when coloured, int32 triangle lists."""
    vtype = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    columns = list(mesh.vertices.T)
    if mesh.colors is not None:
        vtype += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        columns += list(mesh.colors.T)
    verts = np.empty(len(mesh.vertices), dtype=vtype)
    for (name, _), column in zip(vtype, columns, strict=True):
        verts[name] = column
    faces = np.empty(len(mesh.faces), dtype=[("n", "u1"), ("v", "<i4", (3,))])
    faces["n"] = 3
    faces["v"] = mesh.faces
    props = "".join(f"property {'float' if t == '<f4' else 'uchar'} {n}\n" for n, t in vtype)
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment written by neuralsurf\n"
        f"element vertex {len(verts)}\n{props}"
        f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    return header.encode("ascii") + verts.tobytes() + faces.tobytes()


def _trimesh_textured(mesh: TexturedMesh, name: str) -> trimesh.Trimesh:
    material = trimesh.visual.material.PBRMaterial(
        name=name,
        baseColorTexture=Image.fromarray(mesh.texture),
        baseColorFactor=[255, 255, 255, 255],
        metallicFactor=0.0,
        roughnessFactor=1.0,
    )
    visual = trimesh.visual.TextureVisuals(uv=mesh.uv, material=material)
    return trimesh.Trimesh(mesh.vertices, mesh.faces, visual=visual, process=False)


# glTF sampler: bilinear magnification, trilinear (mipmapped) minification, clamped edges.
GLTF_SAMPLER = {"magFilter": 9729, "minFilter": 9987, "wrapS": 33071, "wrapT": 33071}


def _unlit_glb(glb: bytes) -> bytes:
    """The GLB with KHR_materials_unlit on every material and :data:`GLTF_SAMPLER` on every
    texture (trimesh writes neither)."""
    magic, version, _ = struct.unpack_from("<4sII", glb, 0)
    size, kind = struct.unpack_from("<I4s", glb, 12)
    if magic != b"glTF" or version != 2 or kind != b"JSON":
        raise ValueError("not a glTF 2 binary with a JSON first chunk")
    doc = json.loads(glb[20 : 20 + size])
    rest = glb[20 + size :]
    for material in doc.get("materials", []):
        material.setdefault("extensions", {})["KHR_materials_unlit"] = {}
    doc["extensionsUsed"] = sorted(set(doc.get("extensionsUsed", [])) | {"KHR_materials_unlit"})
    if doc.get("textures"):
        doc["samplers"] = [GLTF_SAMPLER]
        for texture in doc["textures"]:
            texture["sampler"] = 0
    text = json.dumps(doc, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 4)
    body = struct.pack("<I4s", len(text), b"JSON") + text + rest
    return struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body


def _mtl(name: str, texture_file: str) -> str:
    # White diffuse (viewers multiply map_Kd by Kd), no specular, no lighting model: the
    # texture already holds the photographed appearance.
    return (
        "# written by neuralsurf\n"
        f"newmtl {name}\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nNs 0\nillum 0\nmap_Kd {texture_file}\n"
    )


def textured_files(mesh: TexturedMesh, path: Path) -> dict[Path, bytes]:
    """The files (path -> contents) of a textured mesh saved as ``path`` (.obj or .glb)."""
    name = path.stem
    match path.suffix.lower():
        case ".glb":
            glb = _trimesh_textured(mesh, name).export(file_type="glb")
            return {path: _unlit_glb(glb)}
        case ".obj":
            text, _ = trimesh.exchange.obj.export_obj(
                _trimesh_textured(mesh, name),
                include_normals=False,
                include_texture=True,
                return_texture=True,
                mtl_name=f"{name}.mtl",
            )
            png = io.BytesIO()
            Image.fromarray(mesh.texture).save(png, format="png")
            return {
                path.with_suffix(".png"): png.getvalue(),
                path.with_suffix(".mtl"): _mtl(name, f"{name}.png").encode(),
                path: text.encode(),
            }
        case _:  # .ply: save_mesh refuses every other suffix first
            raise NeuralsurfError(
                f"cannot save a textured mesh as {where(path)}: PLY carries vertex colours, "
                "not a texture (save as .glb or .obj, or leave out --texture)"
            )


def save_mesh(mesh: Mesh | TexturedMesh, path: Path | str) -> None:
    """Save as .ply (binary, with vertex colours if present), .obj or .glb, atomically.

    A :class:`TexturedMesh` is saved as .glb (texture embedded) or .obj (with NAME.mtl and
    NAME.png beside it, written before the .obj that names them)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in SAVE_SUFFIXES:
        raise NeuralsurfError(
            f"cannot save mesh {where(path)}: unknown format '{suffix}' "
            f"(expected {', '.join(SAVE_SUFFIXES)})"
        )
    if isinstance(mesh, TexturedMesh):
        for file, data in textured_files(mesh, path).items():
            atomic_write(file, data)
        return
    if suffix == ".ply":
        data = ply_bytes(mesh)
    else:
        tm = trimesh.Trimesh(mesh.vertices, mesh.faces, vertex_colors=mesh.colors, process=False)
        data = tm.export(file_type=suffix[1:])
        data = data.encode() if isinstance(data, str) else data
    atomic_write(path, data)


def _colors(geom: trimesh.Trimesh) -> np.ndarray | None:
    visual = geom.visual
    if getattr(visual, "kind", None) != "vertex":
        return None
    colors = np.asarray(visual.vertex_colors)
    return colors[:, :3].astype(np.uint8) if len(colors) == len(geom.vertices) else None


def load_geometry(path: Path | str) -> Mesh | PointCloud:
    """A mesh, or a point cloud when the file has vertices but no faces (ply/obj/glb/off/stl).

    Multi-part files (glTF scenes) are flattened with their node transforms applied.
    """
    path = Path(path)
    if not path.exists():
        raise NeuralsurfError(f"mesh {where(path)} does not exist")
    if not path.is_file():
        raise NeuralsurfError(f"mesh {where(path)} is not a file")
    if path.suffix.lower() not in LOAD_SUFFIXES:
        raise NeuralsurfError(
            f"cannot read mesh {where(path)}: unknown format '{path.suffix}' "
            f"(expected {', '.join(LOAD_SUFFIXES)})"
        )
    try:
        geom = trimesh.load(path, process=False)
        if isinstance(geom, trimesh.Scene):
            parts = [g for g in geom.dump() if isinstance(g, trimesh.Trimesh | trimesh.PointCloud)]
            meshes = [g for g in parts if isinstance(g, trimesh.Trimesh) and len(g.faces)]
            if meshes:
                geom = trimesh.util.concatenate(meshes) if len(meshes) > 1 else meshes[0]
            elif parts:
                geom = trimesh.PointCloud(np.concatenate([np.asarray(g.vertices) for g in parts]))
    except Exception as exc:  # trimesh raises many types for malformed files
        raise NeuralsurfError(f"cannot read mesh {where(path)}: {exc}") from None
    vertices = np.asarray(getattr(geom, "vertices", np.zeros((0, 3))), dtype=np.float64)
    if len(vertices) == 0:
        raise NeuralsurfError(f"mesh {where(path)} contains no geometry")
    if not np.all(np.isfinite(vertices)):
        raise NeuralsurfError(f"mesh {where(path)} has NaN or inf vertex coordinates")
    if not (isinstance(geom, trimesh.Trimesh) and len(geom.faces)):
        return PointCloud(vertices)
    faces = np.asarray(geom.faces)
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise NeuralsurfError(f"mesh {where(path)} has face indices outside its vertex list")
    return Mesh(vertices, faces, _colors(geom))


def load_mesh(path: Path | str) -> Mesh:
    """A triangle mesh from ply/obj/glb/off/stl; a file without faces is an error."""
    geom = load_geometry(path)
    if isinstance(geom, PointCloud):
        raise NeuralsurfError(
            f"mesh {where(path)} has no faces (it is a point cloud of {len(geom.points)} points)"
        )
    return geom
