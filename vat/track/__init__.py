"""Tracking stage: per camera, the detector's boxes over the survey's frames joined into
tracks, SORT (Bewley et al., 2016, see :mod:`vat.track.sort`) or SORT moved by the robot's
own motion (:mod:`vat.track.ego`).

The survey stage (``track_workspace``) runs, per camera, either tracker over every survey
frame, with one ``IdAllocator`` for the survey:

* ``sort`` (``TrackConfig.tracker``): ``SortTracker``, the paper's SORT with the
  thesis' parameters, stepped by the real time between frames (``frame_steps``: a
  failed log point is a step of about 2 frame intervals; for regular frames this is the
  reference exactly, and ``time_scaled=False`` gives one step per frame).
* ``ego`` (the default): ``EgoSortTracker``, which moves every prediction by the image
  motion the known camera motion causes (``warp_boxes``: fisheye unproject, rigid
  motion with the track's distance from the container height, project), keeps the box
  still otherwise, and revives tracks lost in a turn or behind an occluder.

``import_tracks`` puts external tracks (MOTChallenge files, CVAT "MOT 1.1" exports) in
place of tracking.  See ``docs/tracking.md``.

Files: ``sort.py`` (the Kalman box track, ``SortTracker``, ID allocation, box helpers,
``track_mot`` / ``track_mot_file`` on MOTChallenge files), ``ego.py`` (ego-motion
geometry: lifting and warping boxes, box planes, ``EgoSortTracker``), ``stage.py``
(``track_workspace``: detections in, tracks out), ``importers.py`` (``import_tracks``).
"""
from .ego import (CAMERA_HEIGHT_PRIOR_M, CONTAINER_HEIGHT_M, EDGE_SAMPLES, LOST_FRAMES, MIN_IN_VIEW, OUTLINE_HISTORY,
                  EgoSortTracker, box_outline, box_plane, lift_boxes, lift_pixels, outline_box, warp_boxes,
                  warp_pixels)
from .importers import import_tracks
from .sort import (BoxTransform, IdAllocator, KalmanBoxTrack, SortTracker, iou_matrix, resolve_preset,
                   track_mot, track_mot_file, xywh_to_xyxy, xyxy_to_xywh)
from .stage import MAX_DT, TRACKERS, frame_steps, load_detections, track_workspace

__all__ = ["CAMERA_HEIGHT_PRIOR_M", "CONTAINER_HEIGHT_M", "EDGE_SAMPLES", "LOST_FRAMES", "MAX_DT", "MIN_IN_VIEW",
           "OUTLINE_HISTORY", "TRACKERS", "BoxTransform", "EgoSortTracker", "IdAllocator",
           "KalmanBoxTrack", "SortTracker", "box_outline", "box_plane", "frame_steps", "import_tracks", "iou_matrix",
           "lift_boxes", "lift_pixels", "load_detections", "outline_box", "resolve_preset", "track_mot",
           "track_mot_file", "track_workspace", "warp_boxes", "warp_pixels", "xywh_to_xyxy", "xyxy_to_xywh"]
