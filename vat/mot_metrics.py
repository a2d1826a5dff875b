"""CLEAR-MOT and identity metrics of tracks against ground truth, via py-motmetrics.

``score_mot`` scores one sequence (one camera), ``score_mot_many`` several plus an
overall row.  Boxes are matched per frame when their IoU is at least ``iou_threshold``
(0.5, MOTChallenge's), the way py-motmetrics' ``eval_motchallenge`` does it:
``compare_to_groundtruth(gt, results, 'iou', distth=1 - iou_threshold)``.

Which rows count, as in MOTChallenge: every results row; ground-truth rows only where the
``conf`` flag (column 7; CVAT's "not ignored") is not 0, and, when ``classes`` is given,
whose class (column 8) is one of them or -1 (no class column).  py-motmetrics' reader
keeps gt rows with ``conf >= 1`` instead; for 0/1 flags that is the same, but a 6-column
gt file (padded with conf -1) would lose every row there and keeps them here.  As in
py-motmetrics' ``mot15-2D`` path, a results box on an ignored gt box counts as a false
positive: MOT16's devkit step that drops such results (``preprocessResult``) is not done.

Metric keys of the returned dicts (counts are ints, the rest floats):

=====================  ==========================================================
mota                   1 - (FN + FP + IDs) / GT boxes
motp_distance          mean (1 - IoU) over matched pairs: py-motmetrics' "MOTP"
motp_overlap           mean IoU over matched pairs: the MOTChallenge devkit's and
                       the thesis' "MOTP" (= 1 - motp_distance)
idf1, idp, idr         identity F1, precision, recall
recall, precision      box recall and precision
num_gt_tracks          GT: distinct ground-truth IDs
mostly_tracked         MT: GT tracks covered >= 80 % of their life
partially_tracked      PT
mostly_lost            ML: GT tracks covered < 20 %
false_positives        FP
false_negatives        FN (misses)
id_switches            IDs
fragmentations         FM
num_gt_boxes           ground-truth boxes that count
num_predictions        results boxes
num_matches            matched pairs
num_frames             frames in gt or results
=====================  ==========================================================
"""
from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np
import pandas as pd

from .errors import VatError
from .mot import CLASS, CONF, read_mot

OVERALL = "OVERALL"
"""Name of the combined row in ``score_mot_many``'s answer."""

# Our key -> py-motmetrics' metric name.
_METRICS = {
    "mota": "mota",
    "motp_distance": "motp",
    "idf1": "idf1",
    "idp": "idp",
    "idr": "idr",
    "recall": "recall",
    "precision": "precision",
    "num_gt_tracks": "num_unique_objects",
    "mostly_tracked": "mostly_tracked",
    "partially_tracked": "partially_tracked",
    "mostly_lost": "mostly_lost",
    "false_positives": "num_false_positives",
    "false_negatives": "num_misses",
    "id_switches": "num_switches",
    "fragmentations": "num_fragmentations",
    "num_gt_boxes": "num_objects",
    "num_predictions": "num_predictions",
    "num_matches": "num_matches",
    "num_frames": "num_frames",
}
_COUNTS = {k for k in _METRICS if k.startswith("num_") or k in (
    "mostly_tracked", "partially_tracked", "mostly_lost", "false_positives",
    "false_negatives", "id_switches", "fragmentations")}

_shim_lock = threading.Lock()


@contextlib.contextmanager
def _numpy2_compat():
    """py-motmetrics 1.4.0's ``iou_matrix`` calls ``np.asfarray``, which NumPy 2.0
    removed.  While the block runs, and only if NumPy lacks it, ``np.asfarray`` is put
    back as ``np.asarray(a, dtype=float64)`` (what it was); it is taken away afterwards,
    so nothing else in the process sees it.  A no-op on NumPy 1.x."""
    with _shim_lock:
        if hasattr(np, "asfarray"):
            yield
            return
        np.asfarray = lambda a, dtype=np.float64: np.asarray(a, dtype=dtype)
        try:
            yield
        finally:
            del np.asfarray


def _load(rows, what: str) -> tuple[np.ndarray, str]:
    if isinstance(rows, (str, Path)):
        return read_mot(rows), str(rows)
    arr = np.asarray(rows, dtype=np.float64)
    if arr.size == 0:
        arr = arr.reshape(0, 10)
    if arr.ndim != 2 or not 6 <= arr.shape[1] <= 10:
        raise ValueError(f"{what}: expected a MOT array (N, 6..10), got shape {arr.shape}")
    if arr.shape[1] < 10:
        arr = np.hstack([arr, -np.ones((len(arr), 10 - arr.shape[1]))])
    return arr, what


def _frame(arr: np.ndarray, where: str) -> pd.DataFrame:
    """MOT array -> the DataFrame py-motmetrics expects: index (FrameId, Id), box columns."""
    ids = arr[:, :2].astype(np.int64)
    dup = pd.MultiIndex.from_arrays([ids[:, 0], ids[:, 1]]).duplicated()
    if dup.any():
        f, i = ids[np.argmax(dup)]
        raise VatError(where, f"ID {i} appears twice in frame {f}")
    index = pd.MultiIndex.from_arrays([ids[:, 0], ids[:, 1]], names=["FrameId", "Id"])
    return pd.DataFrame(arr[:, 2:6], index=index, columns=["X", "Y", "Width", "Height"])


def _accumulate(gt, results, iou_threshold: float, classes: Iterable[int] | None):
    import motmetrics as mm

    if not 0.0 < iou_threshold <= 1.0:
        raise ValueError(f"iou_threshold must be in (0, 1], got {iou_threshold}")
    gt_arr, gt_where = _load(gt, "gt")
    res_arr, res_where = _load(results, "results")
    keep = gt_arr[:, CONF] != 0
    if classes is not None:
        wanted = np.asarray(list(classes), dtype=np.float64)
        keep &= (gt_arr[:, CLASS] == -1) | np.isin(gt_arr[:, CLASS], wanted)
    gt_df = _frame(gt_arr[keep], gt_where)
    res_df = _frame(res_arr, res_where)
    with _numpy2_compat():
        return mm.utils.compare_to_groundtruth(gt_df, res_df, "iou", distth=1.0 - iou_threshold)


def _row(values: Mapping) -> dict:
    row = {}
    for key, name in _METRICS.items():
        v = float(values[name])
        row[key] = int(v) if key in _COUNTS else v
    row["motp_overlap"] = 1.0 - row["motp_distance"]
    return row


def score_mot(gt, results, iou_threshold: float = 0.5,
              classes: Iterable[int] | None = None) -> dict:
    """Scores one sequence's tracks.

    in:  gt, results: MOTChallenge files (paths) or MOT arrays (N, 6..10) as ``read_mot``
         gives them (frames from 1, boxes in pixels); iou_threshold: least IoU of a match;
         classes: ground-truth class ids that count (None: all).
    out: dict of the metrics in this module's table (ratios in [0, 1], not percent).
    """
    import motmetrics as mm

    acc = _accumulate(gt, results, iou_threshold, classes)
    values = mm.metrics.create().compute(acc, metrics=list(_METRICS.values()),
                                         return_dataframe=False)
    return _row(values)


def score_mot_many(sequences: Mapping[str, tuple], iou_threshold: float = 0.5,
                   classes: Iterable[int] | None = None) -> dict[str, dict]:
    """Scores several sequences (e.g. the five cameras of a survey).

    in:  sequences: name -> (gt, results), each as in ``score_mot``.
    out: name -> metrics dict, in the given order, then ``OVERALL`` -> the metrics of all
         sequences together (counts summed, ratios recomputed from the sums, as
         py-motmetrics' ``compute_many(generate_overall=True)``).
    """
    import motmetrics as mm

    names = list(sequences)
    if OVERALL in names:
        raise VatError(OVERALL, f"a sequence may not be called {OVERALL!r} (reserved for the total row)")
    if not names:
        return {}
    accs = [_accumulate(*sequences[n], iou_threshold, classes) for n in names]
    summary = mm.metrics.create().compute_many(
        accs, metrics=list(_METRICS.values()), names=names, generate_overall=True)
    return {str(name): _row(summary.loc[name]) for name in [*names, OVERALL]}


def format_mot_table(rows: Mapping[str, dict]) -> str:
    """A plain-text table of ``score_mot_many``'s answer (or ``{name: score_mot(...)}``),
    MOTChallenge column order; MOTA, MOTP (as IoU overlap), IDF1, Rcll, Prcn in percent."""
    head = ["", "IDF1", "Rcll", "Prcn", "GT", "MT", "PT", "ML", "FP", "FN", "IDs", "FM",
            "MOTA", "MOTP"]
    lines = []
    for name, r in rows.items():
        lines.append([str(name)]
                     + [f"{100 * r[k]:.1f}" for k in ("idf1", "recall", "precision")]
                     + [str(r[k]) for k in ("num_gt_tracks", "mostly_tracked", "partially_tracked",
                                            "mostly_lost", "false_positives", "false_negatives",
                                            "id_switches", "fragmentations")]
                     + [f"{100 * r['mota']:.1f}", f"{100 * r['motp_overlap']:.1f}"])
    widths = [max(len(x) for x in col) for col in zip(head, *lines)]
    fmt = lambda cells: "  ".join(c.ljust(w) if i == 0 else c.rjust(w)
                                  for i, (c, w) in enumerate(zip(cells, widths)))
    return "\n".join(fmt(c) for c in [head, *lines])
