"""The inventory: what the yard operator gets.

in:  ``WORKSPACE/models.json`` (from :mod:`vat.model`), ``clouds/``, the survey.
out: ``inventory.json``, ``inventory.csv``, ``inventory.geojson`` (footprints as polygons
     in the ``vision`` frame, metres; GeoJSON readers show them as planar coordinates),
     and ``export/``: ``containers.ply`` (the points, coloured per container), ``models.ply``
     (the models as one triangle mesh), ``trajectory.ply`` (the robot's path as a line set).
     All open in MeshLab, CloudCompare and Open3D.

Per container: its id, AprilTag ID and/or ISO 6346 code (with the number of frames that read
it: a code read once is a weaker claim than one read in several frames), centre (x, y, z), size class,
heading (degrees, counter-clockwise from the vision x axis, modulo 180), footprint polygon,
number of points, the tracks and cameras that saw it, first and last frame, uncertainty (m).
The size: ``size_source`` (``code``: the painted size-type code decided what the geometry
left open; ``geometry``: the fit alone, no code read or the code disagreed with what the
fit decided; ``both``: the fit decided and the code agrees), ``size_margin`` (how sure: the
next size class's fit cost above the best, as a share of the best; ``length_margin`` and
``height_margin`` the same for the other length and height), ``length`` (``20ft``,
``40ft`` or ``unknown``) and ``height`` (``standard``, ``high_cube`` or ``unknown``).  A
container of unknown length (a door end seen head-on, no code read) is drawn as the
shortest box behind the end face it shows, ``end_face`` (x, y, z): that is where it is.
``roof_height_m``: where the fit left the height open, the roof height the track boxes'
top edges show (``vat.model.size.roof_height``; None where it was not needed).
"""
from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from .errors import VatError
from .io import atomic_path, read_cloud_ply, write_json, write_text
from .workspace import Workspace, read_cloud_index, read_models

CSV_FIELDS = ["id", "tag_id", "iso_code", "iso_code_votes", "x", "y", "z", "size_class", "heading_deg", "n_points", "cameras",
              "tracks", "first_frame", "last_frame", "uncertainty_m", "size_source", "size_margin", "length", "height",
              "end_face_x", "end_face_y"]
SIZE_FIELDS = ("size_source", "size_margin", "length_margin", "height_margin", "length", "height", "end_face",
               "size_code_class", "size_code_conflict", "roof_height_m")

_PALETTE = np.array([[230, 25, 75], [60, 180, 75], [255, 225, 25], [0, 130, 200], [245, 130, 48], [145, 30, 180],
                     [70, 240, 240], [240, 50, 230], [210, 245, 60], [250, 190, 212], [0, 128, 128],
                     [220, 190, 255], [170, 110, 40], [128, 0, 0], [170, 255, 195], [128, 128, 0]], np.uint8)


def container_colour(i: int) -> np.ndarray:
    return _PALETTE[i % len(_PALETTE)]


def load_models(workspace) -> dict:
    return read_models(workspace)


def inventory_workspace(workspace, log=print) -> list[dict]:
    """The inventory stage (``vat run``'s last step)."""
    return write_inventory(workspace, log=log)


def write_inventory(workspace, log=print) -> list[dict]:
    """``models.json`` -> the inventory files and the 3D exports."""
    ws = Path(workspace)
    doc = load_models(ws)
    items = []
    for m in doc["containers"]:
        items.append({k: m.get(k) for k in ("id", "tag_id", "iso_code", "iso_code_votes", "center", "size_class", "heading_deg",
                                            "footprint", "size", "radius", "n_points", "tracks", "cameras",
                                            "first_frame", "last_frame", "uncertainty_m")})
        items[-1].update({k: m.get(k) for k in SIZE_FIELDS})
    inv = {"frame": "vision", "units": "m", "model_kind": doc.get("kind"), "count": len(items), "containers": items}
    write_json(Workspace(ws).inventory, inv)

    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(CSV_FIELDS)
    for it in items:
        x, y, z = it["center"]
        w.writerow([it["id"], "" if it["tag_id"] is None else it["tag_id"], it["iso_code"] or "",
                    it.get("iso_code_votes") or 0, x, y, z,
                    it["size_class"] or "", "" if it["heading_deg"] is None else it["heading_deg"], it["n_points"],
                    " ".join(it["cameras"] or []), " ".join(it["tracks"] or []), it["first_frame"], it["last_frame"],
                    "" if it["uncertainty_m"] is None else it["uncertainty_m"],
                    it.get("size_source") or "", "" if it.get("size_margin") is None else it["size_margin"],
                    it.get("length") or "", it.get("height") or "",
                    *(it["end_face"][:2] if it.get("end_face") else ("", ""))])
    write_text(ws / "inventory.csv", buf.getvalue())

    features = []
    for it in items:
        geom = None
        if it["footprint"]:
            ring = [list(map(float, p)) for p in it["footprint"]]
            geom = {"type": "Polygon", "coordinates": [ring + [ring[0]]]}
        else:
            geom = {"type": "Point", "coordinates": [float(it["center"][0]), float(it["center"][1])]}
        props = {k: it[k] for k in ("id", "tag_id", "iso_code", "size_class", "heading_deg", "n_points",
                                    "uncertainty_m", "size_source", "size_margin", "length", "height", "end_face")}
        features.append({"type": "Feature", "geometry": geom, "properties": props})
    write_json(ws / "inventory.geojson", {"type": "FeatureCollection", "features": features,
                                          "properties": {"frame": "vision", "units": "m"}})
    export_scene(ws, doc["containers"])
    log(f"inventory: {len(items)} containers -> {ws / 'inventory.json'}, inventory.csv, inventory.geojson, export/")
    return items


def model_mesh(m: dict):
    """An Open3D triangle mesh of one model (a box, or the thesis' sphere)."""
    import open3d as o3d
    if m.get("footprint") and m.get("size"):
        L, W, H = m["size"]
        mesh = o3d.geometry.TriangleMesh.create_box(L, W, H)
        mesh.translate([-L / 2, -W / 2, -H / 2])
        yaw = np.radians(m["heading_deg"] or 0.0)
        R = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        mesh.rotate(R, center=[0, 0, 0])
        mesh.translate(m["center"])
        return mesh
    mesh = o3d.geometry.TriangleMesh.create_sphere(radius=float(m.get("radius") or 1.0), resolution=12)
    mesh.translate(m["center"])
    return mesh


def scene_geometry(workspace, models: list[dict]):
    """Open3D geometries of the scene: coloured points, model meshes, the trajectory."""
    import open3d as o3d
    from .survey import load_survey
    ws = Path(workspace)
    index = read_cloud_index(ws) if Workspace(ws).cloud_index.is_file() else {}
    pts, cols = [], []
    meshes = o3d.geometry.TriangleMesh()
    for i, m in enumerate(models):
        col = container_colour(i)
        for name in m.get("tracks") or []:
            meta = index.get(name)
            if meta:
                xyz = read_cloud_ply(Workspace(ws).clouds / meta["file"])["xyz"]
                pts.append(xyz)
                cols.append(np.tile(col, (len(xyz), 1)))
        mesh = model_mesh(m)
        mesh.paint_uniform_color(col / 255.0)
        meshes += mesh
    cloud = o3d.geometry.PointCloud()
    if pts:
        cloud.points = o3d.utility.Vector3dVector(np.concatenate(pts))
        cloud.colors = o3d.utility.Vector3dVector(np.concatenate(cols) / 255.0)
    survey = load_survey(ws, check_images=False)
    path = np.array([f.T_vision_body[:3, 3] for f in survey.frames])
    traj = o3d.geometry.LineSet(o3d.utility.Vector3dVector(path),
                                o3d.utility.Vector2iVector(np.c_[np.arange(len(path) - 1), np.arange(1, len(path))]))
    traj.paint_uniform_color([1.0, 0.5, 0.0])
    return cloud, meshes, traj


def export_scene(workspace, models: list[dict]) -> None:
    import open3d as o3d
    ws = Path(workspace)
    cloud, meshes, traj = scene_geometry(ws, models)
    Workspace(ws).export.mkdir(exist_ok=True)
    for name, writer, geom in (("containers.ply", o3d.io.write_point_cloud, cloud),
                               ("models.ply", o3d.io.write_triangle_mesh, meshes),
                               ("trajectory.ply", o3d.io.write_line_set, traj)):
        if name == "containers.ply" and not cloud.has_points():
            continue  # models without clouds (made elsewhere): no points to colour
        with atomic_path(Workspace(ws).export / name) as tmp:
            if not writer(str(tmp), geom):
                raise VatError(Workspace(ws).export / name, "Open3D could not write it")
