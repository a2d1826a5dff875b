"""Looking at a survey's result: ``vat view`` (an interactive Open3D window with the points,
the container models, the robot's path and labels), ``vat render`` (the same scene drawn
offscreen to a PNG, no display needed) and a top-down plot like the thesis' figure 3.26."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .errors import VatError
from .inventory import container_colour, model_mesh, scene_geometry
from .workspace import Workspace, read_inventory


def _inventory(workspace) -> list[dict]:
    return read_inventory(workspace)["containers"]


def _label(m: dict) -> str:
    parts = [m.get("id") or "?"]
    if m.get("tag_id") is not None:
        parts.append(f"tag {m['tag_id']}")
    if m.get("iso_code"):
        parts.append(m["iso_code"])
    return " ".join(parts)


def view(workspace) -> None:
    """Interactive window (needs a display)."""
    if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        raise VatError("view", "no display here: use `vat render WORKSPACE --out scene.png` for a picture")
    import open3d as o3d
    models = _inventory(workspace)
    cloud, meshes, traj = scene_geometry(workspace, models)
    vis = o3d.visualization.O3DVisualizer("vat: " + str(workspace), 1400, 900)
    vis.show_settings = True
    vis.add_geometry("points", cloud)
    meshes.compute_vertex_normals()
    mat = o3d.visualization.rendering.MaterialRecord()
    mat.shader = "defaultLitTransparency"
    mat.base_color = [1, 1, 1, 0.45]
    vis.add_geometry("models", meshes, mat)
    vis.add_geometry("trajectory", traj)
    for m in models:
        vis.add_3d_label(np.asarray(m["center"]) + [0, 0, 1.8], _label(m))
    vis.reset_camera_to_default()
    app = o3d.visualization.gui.Application.instance
    app.initialize()
    app.add_window(vis)
    app.run()


def render(workspace, out, width: int = 1600, height: int = 1000) -> Path:
    """Draw the scene offscreen (Open3D's renderer on the CPU: Mesa's Vulkan or EGL) to PNG."""
    import open3d as o3d
    from open3d.visualization import rendering
    models = _inventory(workspace)
    cloud, _, traj = scene_geometry(workspace, models)
    try:
        r = rendering.OffscreenRenderer(width, height)
    except Exception as e:  # no EGL / Vulkan
        raise VatError("render", f"Open3D cannot render offscreen here ({e}); install libegl1 or "
                                 "libvulkan1 + mesa-vulkan-drivers (make setup does)") from None
    r.scene.set_background([1, 1, 1, 1])
    pm = rendering.MaterialRecord()
    pm.shader = "defaultUnlit"
    pm.point_size = 3.0
    if cloud.has_points():
        r.scene.add_geometry("points", cloud, pm)
    for i, m in enumerate(models):
        mesh = model_mesh(m)
        mesh.compute_vertex_normals()
        mesh.paint_uniform_color(container_colour(i) / 255.0)
        mm = rendering.MaterialRecord()
        mm.shader = "defaultLitTransparency"
        mm.base_color = [1, 1, 1, 0.5]
        r.scene.add_geometry(f"model{i}", mesh, mm)
    lm = rendering.MaterialRecord()
    lm.shader = "unlitLine"
    lm.line_width = 3.0
    r.scene.add_geometry("trajectory", traj, lm)
    pts = [np.asarray(m["center"]) for m in models] + [np.asarray(traj.points)]
    allp = np.vstack([p.reshape(-1, 3) for p in pts])
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    centre = (lo + hi) / 2
    span = float(np.linalg.norm(hi - lo)) + 5
    eye = centre + np.array([-0.35, -0.6, 0.55]) * span
    r.setup_camera(50.0, centre, eye, [0, 0, 1])
    img = r.render_to_image()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.stem}.tmp.png")
    o3d.io.write_image(str(tmp), img)
    os.replace(tmp, out)
    return out


def topdown(workspace, out) -> Path:
    """Top-down plot: the robot's path, the models' footprints with their labels, the points,
    and the true footprints (dashed) when the workspace has a truth/."""
    import json

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from .survey import load_survey
    ws = Path(workspace)
    models = _inventory(ws)
    cloud, _, _ = scene_geometry(ws, models)
    survey = load_survey(ws, check_images=False)
    path = np.array([f.T_vision_body[:3, 3] for f in survey.frames])
    fig, ax = plt.subplots(figsize=(10, 8))
    if cloud.has_points():
        P = np.asarray(cloud.points)
        ax.scatter(P[:, 0], P[:, 1], s=0.5, c=np.asarray(cloud.colors), alpha=0.5, linewidths=0)
    truth = Workspace(ws).truth / "containers.json"
    if truth.is_file():
        for c in json.loads(truth.read_text())["containers"]:
            fp = np.array(c["footprint"] + [c["footprint"][0]])
            ax.plot(fp[:, 0], fp[:, 1], "k--", lw=0.8)
            ax.annotate(c["id"], c["center"][:2], color="0.4", fontsize=7, ha="center", va="top")
    for i, m in enumerate(models):
        col = container_colour(i) / 255.0
        if m.get("footprint"):
            fp = np.array(m["footprint"] + [m["footprint"][0]])
            ax.plot(fp[:, 0], fp[:, 1], "-", color=col, lw=2)
        else:
            ax.add_patch(plt.Circle(m["center"][:2], m.get("radius") or 1.0, fill=False, color=col, lw=2))
        ax.annotate(_label(m), m["center"][:2], color=col, fontsize=8, ha="center", va="bottom", weight="bold")
    ax.plot(path[:, 0], path[:, 1], "-o", color="tab:orange", ms=2, lw=1, label="robot path")
    ax.plot(path[0, 0], path[0, 1], "^", color="tab:orange", ms=10)
    # Frame the containers and the path; stray far points would shrink the plot.
    keep = [path[:, :2]] + [np.asarray(m.get("footprint") or [m["center"][:2]]) for m in models]
    ext = np.vstack(keep)
    lo, hi = ext.min(axis=0) - 6, ext.max(axis=0) + 6
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, vision)")
    ax.set_ylabel("y (m, vision)")
    ax.set_title(f"{len(models)} containers" + (" (dashed: truth)" if truth.is_file() else ""))
    ax.legend(loc="best")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.stem}.tmp.png")
    fig.savefig(tmp, dpi=120, bbox_inches="tight")
    plt.close(fig)
    os.replace(tmp, out)
    return out
