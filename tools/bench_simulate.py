"""Benchmark: how long the simulator takes per image.

    .venv/bin/python tools/bench_simulate.py [SCENE.yaml] [--images 10]

Renders a few views of the scene (full resolution unless the scene says otherwise) in
this process and prints the wall and CPU seconds per image, and what that means for the
whole survey on this machine's cores (`vat simulate` renders with one process per core).
CPU time is less disturbed than wall time when other jobs share the machine.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scene", nargs="?", default=str(REPO / "configs" / "scenes" / "thesis_sunny.yaml"))
    ap.add_argument("--images", type=int, default=10)
    args = ap.parse_args()
    from vat.simulate import build_world
    from vat.simulate.render import render
    from vat.simulate.route import capture_times, plan_trajectory, spot_cam_rig
    from vat.simulate.scene import load_scene
    from vat.survey import CAMERA_NAMES
    scene = load_scene(args.scene)
    t0, c0 = time.perf_counter(), time.process_time()
    world = build_world(scene)
    rig = spot_cam_rig(scene.image_scale)
    rays = {c: rc.camera.pixel_rays() for c, rc in rig.items()}
    setup_wall, setup_cpu = time.perf_counter() - t0, time.process_time() - c0
    traj = plan_trajectory(scene.route, scene.speed, scene.yaw_rate)
    times = capture_times(traj.duration, scene.fps, scene.drop_prob, np.random.default_rng(scene.seed))
    n_survey = len(times) * len(CAMERA_NAMES)
    walls, cpus = [], []
    for k in range(args.images):
        t = times[int(k * len(times) / args.images)]
        cam = CAMERA_NAMES[k % len(CAMERA_NAMES)]
        rc = rig[cam]
        t0, c0 = time.perf_counter(), time.process_time()
        render(world, rc.camera, rays[cam], traj.pose(t) @ rc.T_body_camera, np.random.default_rng(k))
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    w, c = float(np.median(walls)), float(np.median(cpus))
    cores = os.cpu_count() or 1
    cam = rig["c2"].camera
    print(f"bench_simulate: {scene.name}, {cam.width}x{cam.height}, {args.images} views")
    print(f"  set-up (textures, rays): {setup_wall:.1f} s wall, {setup_cpu:.1f} s CPU")
    print(f"  per image: median {w:.2f} s wall, {c:.2f} s CPU")
    print(f"  whole survey ({n_survey} images) on {cores} cores: about {n_survey * c / cores / 60:.1f} min "
          f"from CPU time, {n_survey * w / cores / 60:.1f} min from wall time")


if __name__ == "__main__":
    main()
