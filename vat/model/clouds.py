"""What the model stage knows of one track: its points (from ``clouds/``), its 2D boxes with
the cameras that saw them, and the identities read on it (``tags.json``, ``codes.json``)."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..geometry import FisheyeCamera

FIRM_READS = 2  # frames a code, tag or size type must be read in to count (a misread is rarely repeated)


@dataclass
class Observation:
    """One 2D track box with the camera that saw it."""
    camera: FisheyeCamera
    cam_from_world: np.ndarray
    box: np.ndarray  # x1, y1, x2, y2 (raw image pixels)
    centre: np.ndarray  # camera centre in vision


@dataclass
class TrackCloud:
    name: str  # "c1:3"
    xyz: np.ndarray
    point_ids: np.ndarray
    observations: list = field(default_factory=list)
    tag_id: int | None = None
    tag_votes: dict = field(default_factory=dict)  # tag ID -> frames it was detected in
    iso_code: str | None = None
    code_votes: dict = field(default_factory=dict)  # ISO 6346 code -> frames that read it
    frames: list = field(default_factory=list)
    size_type: str | None = None  # ISO 6346 size-type code read under the code ("42G1")
    size_type_votes: dict = field(default_factory=dict)  # size-type code -> frames that read it

    @property
    def strong_code(self) -> str | None:
        """A code read in at least two frames: firm enough to keep two tracks apart.  A
        misread that happens to pass the check digit is rarely repeated."""
        if not self.code_votes:
            return None
        code, n = max(self.code_votes.items(), key=lambda kv: (kv[1], kv[0]))
        return code if n >= FIRM_READS else None

    @property
    def firm_tag(self) -> int | None:
        """The tag ID, when detected in at least two frames (as ``strong_code``; without
        vote counts, the tag as given): a box that spans a neighbour for a frame can
        catch the neighbour's tag once."""
        if self.tag_id is None or not self.tag_votes:
            return self.tag_id
        return self.tag_id if self.tag_votes.get(self.tag_id, 0) >= FIRM_READS else None

