"""Reconstruction: masked SIFT features of each track, matched with the known rig poses,
triangulated and refined (structure only) in pycolmap.

in:  ``WORKSPACE/survey`` (rig, frames with ``T_vision_body``, images) and per-camera tracks
     ``WORKSPACE/tracks/cN.txt`` (MOTChallenge; frame = survey frame index + 1), or any
     folder of such files (``truth/mot`` for the ground-truth tracks, as the thesis did).
out: ``WORKSPACE/sparse/``  a COLMAP model (cameras, images, points3D, rigs, frames) with
     the survey's poses untouched: one rig (the ring cameras, reference sensor c2 when the
     rig has it), one frame per capture; plus ``track_links.json`` (which tracks, of which
     cameras, share points) and ``point_tracks.json`` (the tracks that observed each point).
     ``WORKSPACE/clouds/``  one PLY per track (``c1_3.ply``: x y z, colour, point3D_id,
     error, n_tracks) and ``all.ply``; ``index.json`` lists them.

Steps (each timed, see ``tools/bench_reconstruct.py``):

1. features: OpenCV SIFT (RootSIFT descriptors) on the crop of every (enlarged) track box,
   not on the whole image; overlapping boxes share one crop.  Each keypoint belongs to
   every track whose enlarged box holds it.
2. matching: the same track over the next ``frame_window - 1`` frames (the thesis' triples)
   and at a few farther offsets (baseline); brute force, Lowe ratio ``cfg.ratio``, mutual
   nearest neighbours; then the epipolar constraint from the known poses: a match is kept
   when it lies within ``cfg.epipolar_px`` of its epipolar line in both images (fisheye:
   the angle to the epipolar plane times the focal length, i.e. the distance on the
   undistorted tangent plane in pixels; pinhole: the exact pixel distance).
   Across cameras (and between different tracks of one camera), track pairs are found
   from a first triangulation: track A's points projected into camera B's images at the
   survey poses must fall inside track B's boxes; the views of B are matched against the
   view of A that looks at those points from the most similar direction.
3. triangulation: matches are joined into feature tracks (union-find); each is triangulated
   with ``pycolmap.estimate_triangulation`` (LO-RANSAC, reprojection residual, fixed poses)
   and kept when its largest triangulation angle reaches ``cfg.min_tri_angle_deg``.
4. bundle adjustment: structure only (poses, rig and intrinsics constant), Cauchy loss;
   then ``cfg.ba_refine`` frees intrinsics, rig and frame poses (under survey position
   priors; by default unless rig.yaml declares the poses exact, see
   :func:`resolve_ba_refine` and :func:`bundle_adjust`);
   then points with a large reprojection error are dropped, and per track the occluder
   test drops points that lie in front of the plane of the track's dominant face (see
   ``_occluder_votes``).

Files, in the order of the steps: ``features.py`` (1), ``matching.py`` (2),
``triangulate.py`` (3), ``bundle.py`` (4), ``occluders.py`` (the point filter after it),
``rig.py`` (the survey as a pycolmap model), ``stage.py`` (``reconstruct``: the steps in
order and the writing), ``accuracy.py`` (points against the truth's boxes).  The PLY
format of the clouds is :func:`vat.io.write_cloud_ply` / :func:`vat.io.read_cloud_ply`.
"""
from ..io import read_cloud_ply
from .accuracy import distance_to_box_surface
from .bundle import AUTO_REFINE, BA_REFINE, bundle_adjust, parse_ba_refine, resolve_ba_refine
from .features import ImageData, extract_features
from .matching import epipolar_distance_px, intra_track_pairs, match_pair
from .rig import build_rig_reconstruction
from .stage import DEFAULTS, load_tracks, reconstruct
from .triangulate import build_feature_tracks, triangulate

__all__ = ["AUTO_REFINE", "BA_REFINE", "DEFAULTS", "ImageData", "build_feature_tracks", "build_rig_reconstruction",
           "bundle_adjust", "distance_to_box_surface", "epipolar_distance_px", "extract_features",
           "intra_track_pairs", "load_tracks", "match_pair", "parse_ba_refine", "read_cloud_ply", "reconstruct",
           "resolve_ba_refine", "triangulate"]
