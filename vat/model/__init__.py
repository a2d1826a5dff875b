"""Container models from the per-track point clouds: cleaning, fitting, merging.

in:  ``WORKSPACE/clouds/`` (one PLY per track, from ``reconstruct``), ``WORKSPACE/tracks/``
     (the 2D boxes), the survey (poses), and ``WORKSPACE/tags.json`` / ``codes.json``
     where the identify stage wrote them.
out: ``WORKSPACE/models.json`` (one model per container, with the tracks that made it),
     consumed by :mod:`vat.inventory`.

Two model kinds (``ModelConfig.kind``):

* ``cuboid`` (default): a yaw-oriented box with the ISO 668 size classes as priors
  (20 ft, 40 ft, standard or high cube).  The yaw comes from the directions along which
  the points line up in walls; the size class and position minimise how far the points lie
  from the box's surface *and* how far the box, projected through the exact rig and poses,
  is from the track's 2D boxes in every frame it was seen.  The second term is what pins a
  box whose far side was never seen.
* ``sphere``: the thesis' RANSAC sphere (1.0 m <= r <= 1.8 m, >= 20 inliers), merged
  greedily while the overlap P = V_intersection / min(V1, V2) exceeds 0.20 (eqs. 3.6-3.11).

Merging cuboids: two track models are one container when their footprints overlap
strongly; never when they carry different identities (tag ID or ISO 6346 code), nor when
one camera saw their tracks side by side at the same time.  Neighbours in a tight row do
not overlap, so they stay apart.  (Shared 3D points are no evidence on their own: a
keypoint inside two overlapping track boxes belongs to both.)  Models left standing inside
one another are refitted clear of each other: two containers cannot stand in one place.

Files, in the order the stage uses them: ``clouds.py`` (a track's points, boxes and
identities), ``points.py`` (cleaning a track's cloud), ``cuboid.py`` (fitting one box),
``sphere.py`` (the thesis' spheres), ``merge.py`` (which track models are one container),
``size.py`` (which size class each container is, the painted code as evidence),
``stage.py`` (``model_workspace``: reading the workspace, building and writing the models).
"""
from ..iso6346 import SIZE_CLASSES
from .clouds import FIRM_READS, Observation, TrackCloud
from .cuboid import AVOID_WEIGHT, OVERLAP_TOLERANCE, SLIDE_STEP_M, Cuboid, estimate_yaw, fit_cuboid, interpenetration
from .merge import MAX_REFIT_RISE, MIN_HEIGHT_SHARE, group_tracks, seen_apart
from .points import clean_points, inside_track_boxes, split_objects
from .size import SizeDecision, decide_size, settle_sizes
from .sphere import Sphere, fit_sphere_ransac, merge_spheres, sphere_overlap
from .stage import SPOT_BODY_HEIGHT, attach_identities, build_models, load_track_clouds, model_workspace

__all__ = ["AVOID_WEIGHT", "FIRM_READS", "MAX_REFIT_RISE", "MIN_HEIGHT_SHARE", "OVERLAP_TOLERANCE", "SIZE_CLASSES",
           "SLIDE_STEP_M", "SPOT_BODY_HEIGHT", "Cuboid", "Observation", "SizeDecision", "Sphere", "TrackCloud",
           "attach_identities", "build_models", "clean_points", "decide_size", "estimate_yaw", "fit_cuboid",
           "fit_sphere_ransac", "group_tracks", "inside_track_boxes", "interpenetration", "load_track_clouds", "merge_spheres", "model_workspace",
           "seen_apart", "settle_sizes", "sphere_overlap", "split_objects"]
