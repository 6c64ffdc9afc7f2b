"""3D Tiles 1.1 of a run: the buildings as one GLB (trimesh) whose faces are coloured by semantic surface and
carry the building's feature id (``EXT_mesh_features`` over an ``EXT_structural_metadata`` table, so that
a click names the building), the dense
cloud as GLB points, each under a ``tileset.json`` whose root transform puts the east-north-up frame of
:class:`~gsrecon.viewer.place.Placement` on the globe. Materials are unlit, the colours
shaded by each face's turn to a fixed light and baked in: the page shows them as written."""

from __future__ import annotations

import json
import pathlib
import struct

import numpy as np
import trimesh

from gsrecon.core.io.atomic import atomic_path, write_json
from gsrecon.core.io.cityjson import face_normal, triangulate_face

SURFACE_RGBA = {"RoofSurface": (214, 39, 40, 255), "WallSurface": (235, 230, 215, 255),
                "GroundSurface": (110, 110, 110, 255)}
OTHER_RGBA = (160, 160, 160, 255)
LIGHT = np.array([-0.35, -0.45, 0.82]) / np.linalg.norm([-0.35, -0.45, 0.82])   # from the south-west, high
SHADE_MIN = 0.6            # a face turned away from the light keeps this share of its colour


def linear_rgb(rgb: np.ndarray) -> np.ndarray:
    """sRGB colours (uint8) in glTF's linear space, so that the page, which writes sRGB, shows them as given."""
    c = np.asarray(rgb, dtype=np.float64) / 255.0
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    return np.round(lin * 255).astype(np.uint8)


def enu_to_gltf(enu: np.ndarray) -> np.ndarray:
    """East-north-up -> glTF's y-up axes (x, y, z) = (e, u, -n); 3D Tiles turns them back to z-up."""
    return np.column_stack([enu[:, 0], enu[:, 2], -enu[:, 1]]).astype(np.float32)


def _unlit(features: int | None):
    """A tree post-processor: every primitive gets one unlit vertex-coloured material and, for ``features``,
    its feature ids from the ``_FEATURE_ID_0`` attribute."""

    def post(tree: dict) -> None:
        tree["asset"]["generator"] = "gsrecon"
        tree["materials"] = [{"pbrMetallicRoughness": {"baseColorFactor": [1, 1, 1, 1], "metallicFactor": 0,
                                                       "roughnessFactor": 1},
                              "extensions": {"KHR_materials_unlit": {}}, "doubleSided": True}]
        used = ["KHR_materials_unlit"]
        for mesh in tree["meshes"]:
            for prim in mesh["primitives"]:
                prim["material"] = 0
                if features is not None and "_FEATURE_ID_0" in prim["attributes"]:
                    prim["extensions"] = {"EXT_mesh_features": {"featureIds": [
                        {"featureCount": features, "attribute": 0, "propertyTable": 0}]}}
        if features is not None:
            used += ["EXT_mesh_features", "EXT_structural_metadata"]
        tree["extensionsUsed"] = used
    return post


def with_property_table(glb: bytes, count: int) -> bytes:
    """``glb`` with an ``EXT_structural_metadata`` property table of ``count`` features holding one property,
    ``index`` (0..count-1, UINT32): Cesium picks single features only where a table backs their ids; the page
    looks their attributes up by that index."""
    n_json = struct.unpack_from("<I", glb, 12)[0]
    doc = json.loads(glb[20:20 + n_json])
    n_bin = struct.unpack_from("<I", glb, 20 + n_json)[0]
    binary = bytearray(glb[28 + n_json:28 + n_json + n_bin])
    binary += b"\0" * (-len(binary) % 8)
    offset = len(binary)
    binary += np.arange(count, dtype="<u4").tobytes()
    binary += b"\0" * (-len(binary) % 8)
    doc["bufferViews"].append({"buffer": 0, "byteOffset": offset, "byteLength": 4 * count})
    doc["buffers"][0]["byteLength"] = len(binary)
    doc.setdefault("extensions", {})["EXT_structural_metadata"] = {
        "schema": {"id": "gsrecon", "classes": {"building": {"properties": {
            "index": {"type": "SCALAR", "componentType": "UINT32"}}}}},
        "propertyTables": [{"class": "building", "count": count,
                            "properties": {"index": {"values": len(doc["bufferViews"]) - 1}}}]}
    text = json.dumps(doc, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 4)
    body = struct.pack("<I4s", len(text), b"JSON") + text + struct.pack("<I4s", len(binary), b"BIN\0") + binary
    return struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body


def _write_glb(path: pathlib.Path, geometry, features: int | None) -> None:
    data = trimesh.exchange.gltf.export_glb(trimesh.Scene(geometry), include_normals=False,
                                            tree_postprocessor=_unlit(features))
    if features is not None:
        data = with_property_table(data, features)
    with atomic_path(path) as tmp:
        pathlib.Path(tmp).write_bytes(data)


def buildings_glb(solids, placement, path: pathlib.Path) -> np.ndarray:
    """The solids as one GLB at ``path`` (feature id = index in ``solids``); returns the ENU bounds [2, 3]."""
    verts, colours, fids = [], [], []
    for k, b in enumerate(solids):
        enu = placement.to_enu(b.vertices)
        for face, sem in zip(b.faces, b.semantics):
            tris = triangulate_face(b.vertices, face)
            if not tris:
                continue
            idx = np.asarray(tris, dtype=np.int64).ravel()
            verts.append(enu[idx])
            rgba = np.array(SURFACE_RGBA.get(sem, OTHER_RGBA), dtype=np.float64)
            rgba[:3] *= SHADE_MIN + (1 - SHADE_MIN) * abs(float(face_normal(b.vertices[face[0]]) @ LIGHT))
            colours.append(np.tile(np.round(rgba), (len(idx), 1)))
            fids.append(np.full(len(idx), k, dtype=np.float32))
    v = np.concatenate(verts)
    rgba = np.concatenate(colours).astype(np.uint8)
    rgba[:, :3] = linear_rgb(rgba[:, :3])
    mesh = trimesh.Trimesh(enu_to_gltf(v), np.arange(len(v)).reshape(-1, 3), process=False, vertex_colors=rgba)
    mesh.vertex_attributes["FEATURE_ID_0"] = np.concatenate(fids)
    _write_glb(path, mesh, len(solids))
    return np.stack([v.min(axis=0), v.max(axis=0)])


def points_glb(xyz: np.ndarray, rgb: np.ndarray | None, placement, path: pathlib.Path) -> np.ndarray:
    """A cloud as GLB points at ``path`` (``rgb`` uint8 [N, 3], else grey); returns the ENU bounds [2, 3]."""
    enu = placement.to_enu(xyz)
    colours = np.full((len(enu), 4), 255, np.uint8)
    colours[:, :3] = linear_rgb(rgb if rgb is not None else np.full((len(enu), 3), 180))
    _write_glb(path, trimesh.PointCloud(enu_to_gltf(enu), colors=colours), None)
    return np.stack([enu.min(axis=0), enu.max(axis=0)])


def write_tileset(path: pathlib.Path, content: str, bounds: np.ndarray, transform: list[float],
                  geometric_error: float = 0.0) -> dict:
    """A one-tile 3D Tiles 1.1 tileset at ``path`` with ``content`` (a GLB beside it) in an ENU box of
    ``bounds`` under the root ``transform``."""
    lo, hi = np.asarray(bounds[0], float), np.asarray(bounds[1], float)
    c, h = (lo + hi) / 2, np.maximum((hi - lo) / 2, 0.5)
    doc = {"asset": {"version": "1.1", "generator": "gsrecon"}, "geometricError": float(np.linalg.norm(h)),
           "root": {"transform": transform, "refine": "ADD", "geometricError": geometric_error,
                    "boundingVolume": {"box": [*c.tolist(), float(h[0]), 0, 0, 0, float(h[1]), 0, 0, 0,
                                               float(h[2])]},
                    "content": {"uri": content}}}
    write_json(path, doc)
    return doc
