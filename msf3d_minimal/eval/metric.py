"""The nuScenes detection metric (mAP, TP errors, NDS), equal to nuscenes-devkit 1.2.0.

Steps, as in the official DetectionEval (filter_eval_boxes, accumulate, calc_ap, calc_tp):
  1. filter GT and predictions alike: ego distance < class range, num_pts != 0, no bicycle or
     motorcycle center inside a bike rack of its sample;
  2. per class and distance threshold: sort predictions by score (ties: higher index first),
     greedy-match each to the closest free GT center (x-y) of its sample, TP if closer than d;
  3. precision/recall on the 101-point recall grid (np.interp, no envelope), TP errors as
     NaN-aware running means re-sampled on the confidence grid;
  4. AP = mean of max(0, p - 0.1) / 0.9 over recall > 0.1; TP error = mean over the reached
     recall range above 0.1; NDS = (5 mAP + sum of max(0, 1 - mTPE)) / 10.

Everything is vectorised with numpy. The greedy matching is sequential only within a sample,
so it runs in rounds: round r matches the r-th prediction (in score order) of every sample at
once, for all four thresholds (`greedy_rounds`); predictions farther than 4 m from every GT of
their sample are skipped first (they can neither match nor take a GT).

Departure: where the official tool crashes because no box at all is left after loading (no
prediction, or no GT box, in the evaluated samples), this returns the all-zero result the
formulas give (every curve the "no prediction" curve) and adds a ``note`` key saying so.
"""

from __future__ import annotations

import time

import numpy as np

from msf3d_minimal.constants import BOX_CORNER_SIGNS, CLASS_RANGE, CLASSES, MAX_BOXES_PER_SAMPLE
from msf3d_minimal.eval.boxes import BoxSet, GroundTruth
from msf3d_minimal.eval.io import load_gt, load_submission

DIST_THS = (0.5, 1.0, 2.0, 4.0)  # matching thresholds on the center distance, metres
DIST_TH_TP = 2.0  # TP errors are read from this threshold's curve
MIN_RECALL = 0.1  # recall below this is ignored by AP and TP errors
MIN_PRECISION = 0.1  # precision below this counts as 0 in AP
MEAN_AP_WEIGHT = 5  # weight of mAP in NDS
NELEM = 101  # recall grid r_i = i / 100
TP_METRICS = ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")
DETAIL_KEYS = ("recall", "precision", "confidence", "trans_err", "vel_err", "scale_err",
               "orient_err", "attr_err")  # fmt: skip
# TP errors the devkit does not compute (undefined for the class): forced to NaN.
FORCED_NAN = {
    "traffic_cone": ("attr_err", "vel_err", "orient_err"),
    "barrier": ("attr_err", "vel_err"),
}
CYCLES = (CLASSES.index("motorcycle"), CLASSES.index("bicycle"))
NO_BOX_NOTE = (
    "no prediction or no GT box is left after loading: the official nuscenes-devkit crashes "
    "here (filter_eval_boxes); this is the all-zero result its formulas give"
)


def config_dict() -> dict:
    """The devkit's cfg serialization (detection_cvpr_2019), as written in metrics_summary."""
    return {
        "class_range": dict(CLASS_RANGE), "dist_fcn": "center_distance", "dist_ths": list(DIST_THS),
        "dist_th_tp": DIST_TH_TP, "min_recall": MIN_RECALL, "min_precision": MIN_PRECISION,
        "max_boxes_per_sample": MAX_BOXES_PER_SAMPLE, "mean_ap_weight": MEAN_AP_WEIGHT,
    }  # fmt: skip


# ----------------------------------------------------------------------------- geometry
def rotation_matrices(q: np.ndarray) -> np.ndarray:
    """[N, 4] quaternions (w, x, y, z) -> [N, 3, 3]; normalised as pyquaternion does (an
    all-zero quaternion stays zero)."""
    q = np.asarray(q, dtype=np.float64)
    ss = np.sum(q * q, axis=1)
    n = np.sqrt(ss)
    scale = np.where((np.abs(1.0 - ss) >= 1e-14) & (n > 0), n, 1.0)
    w, x, y, z = (q / scale[:, None]).T
    return np.stack([
        w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z,
    ], axis=1).reshape(-1, 3, 3)  # fmt: skip


def quaternion_yaw(q: np.ndarray) -> np.ndarray:
    """[N, 4] (w, x, y, z) -> yaw [N]: atan2 of the rotated x axis (0 for a zero quaternion)."""
    r = rotation_matrices(q)  # (N, 3, 3)
    return np.arctan2(r[:, 1, 0], r[:, 0, 0])


def angle_diff(a: np.ndarray, b: np.ndarray, period: np.ndarray) -> np.ndarray:
    """Signed smallest difference a - b with the given period (floor modulo), in (-pi, pi]."""
    d = np.mod(a - b + period / 2, period) - period / 2
    return np.where(d > np.pi, d - 2 * np.pi, d)


def points_in_racks(points: np.ndarray, racks: np.ndarray, size, rotation) -> np.ndarray:
    """points [K, 3] against box k of racks [K, 3] (centers), size [K, 3], rotation [K, 4]
    -> bool [K]: inside, boundaries included (the devkit's points_in_box, corner 0 based)."""
    signs = np.asarray(BOX_CORNER_SIGNS, dtype=np.float64).T  # (3, 8): along l, w, h
    local = signs[None] * (size[:, [1, 0, 2]] / 2)[:, :, None]  # (K, 3, 8)
    corners = rotation_matrices(rotation) @ local + racks[:, :, None]  # (K, 3, 8)
    p1 = corners[:, :, 0]
    axes = [corners[:, :, c] - p1 for c in (4, 1, 3)]  # x, y, z edges from corner 0
    v = points - p1
    inside = np.ones(len(points), dtype=bool)
    for e in axes:
        ev = np.sum(e * v, axis=1)
        inside &= (ev >= 0) & (ev <= np.sum(e * e, axis=1))
    return inside


# ----------------------------------------------------------------------------- filtering
def ego_distance(boxes: BoxSet, ego: np.ndarray) -> np.ndarray:
    """x-y distance [N] of each box center from its sample's key-frame LiDAR ego pose."""
    e = boxes.translation - ego[boxes.sample]  # (N, 3)
    return np.sqrt(np.sum(e[:, :2] ** 2, axis=1))


def keep_mask(boxes: BoxSet, gt: GroundTruth) -> np.ndarray:
    """bool [N]: the official filter (class range, num_pts != 0, bike racks)."""
    rng = np.array([CLASS_RANGE[c] for c in CLASSES], dtype=np.float64)
    keep = (ego_distance(boxes, gt.ego) < rng[boxes.label]) & (boxes.num_pts != 0)
    racks = gt.racks
    cyc = np.nonzero(keep & np.isin(boxes.label, CYCLES))[0]
    if len(cyc) and len(racks):
        # pairs (cycle box, rack of the same sample); racks are stored sample by sample
        start = np.searchsorted(racks.sample, boxes.sample[cyc], side="left")
        stop = np.searchsorted(racks.sample, boxes.sample[cyc], side="right")
        cnt = stop - start
        box_i = np.repeat(cyc, cnt)
        rack_i = np.repeat(start - np.cumsum(cnt) + cnt, cnt) + np.arange(cnt.sum())
        inside = points_in_racks(
            boxes.translation[box_i], racks.translation[rack_i], racks.size[rack_i],
            racks.rotation[rack_i],
        )  # fmt: skip
        keep[box_i[inside]] = False
    return keep


# ----------------------------------------------------------------------------- matching
def xy_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Center distance in x-y of [..., 2] arrays (inf where b is inf: an empty GT slot)."""
    d = a - b
    return np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1])


def greedy_rounds(rounds: list, dist_fn, n_samples: int, n_slots: int, ths, n_pred: int):
    """The devkit's greedy matching, one prediction of every sample per round.

    rounds: list of (k, s): prediction indices k [A] and their samples s [A], all distinct, each
    sample's predictions in descending-score order across the rounds; dist_fn(k, s) -> [A, G]
    distances to the GT slots of each sample (inf on empty slots); ths [T] thresholds.
    Returns int64 [T, n_pred]: the matched GT slot, or -1 (false positive). Each prediction
    takes the closest GT still free (first slot on equal distance); it is a TP (and takes the
    GT) only if that distance < th. Samples are independent, so a round can serve all at once.
    """
    ths = np.asarray(ths, dtype=np.float64)
    out = np.full((len(ths), n_pred), -1, dtype=np.int64)
    taken = np.zeros((len(ths), n_samples, n_slots), dtype=bool)
    for k, s in rounds:
        d = np.where(taken[:, s], np.inf, dist_fn(k, s))  # (T, A, G)
        j = d.argmin(axis=2)  # (T, A)
        t, a = np.nonzero(np.take_along_axis(d, j[..., None], 2)[..., 0] < ths[:, None])
        taken[t, s[a], j[t, a]] = True
        out[t, k[a]] = j[t, a]
    return out


def greedy_match(dist: np.ndarray, ths: np.ndarray) -> np.ndarray:
    """Greedy matching of one sample and class: dist [P, G] x-y distances, predictions in
    descending-score order, GT in list order; ths [T]. Returns int64 [T, P]: matched GT index,
    or -1 (the rule of `greedy_rounds`, one prediction per round)."""
    P, G = dist.shape
    ths = np.asarray(ths, dtype=np.float64)
    live = np.nonzero(dist.min(axis=1) < ths.max())[0] if G else []  # others: FP everywhere
    rounds = [(np.array([p]), np.zeros(1, dtype=np.int64)) for p in live]
    return greedy_rounds(rounds, lambda k, s: dist[k], 1, G, ths, P)


def gt_slots(gt: BoxSet) -> tuple[np.ndarray, np.ndarray]:
    """GT grouped by sample, list order, padded to G slots: (index [S, G] into gt, -1 on an
    empty slot; x-y [S, G, 2], inf on an empty slot)."""
    by = np.argsort(gt.sample, kind="stable")
    s = gt.sample[by]
    count = np.bincount(s, minlength=len(gt.tokens))
    pos = np.arange(len(s)) - (np.cumsum(count) - count)[s]  # place within the sample
    index = np.full((len(count), count.max()), -1, dtype=np.int64)
    xy = np.full((len(count), count.max(), 2), np.inf)
    index[s, pos], xy[s, pos] = by, gt.translation[by, :2]
    return index, xy


def match_class(pred: BoxSet, gt: BoxSet, ths=DIST_THS) -> tuple[np.ndarray, np.ndarray]:
    """Match all predictions of one class against the GT of that class, all samples pooled.

    Returns (order, gt_of [T, P]): ``order`` [P] sorts the predictions by descending score
    (ties: higher original index first, as the devkit's reversed ascending sort of (score, i));
    gt_of[t, r] is the index into ``gt`` matched by the prediction at rank r, or -1.
    """
    ths = np.asarray(ths, dtype=np.float64)
    order = np.argsort(pred.score, kind="stable")[::-1]  # (P,)
    P = len(order)
    if P == 0 or len(gt) == 0:
        return order, np.full((len(ths), P), -1, dtype=np.int64)
    index, gxy = gt_slots(gt)  # (S, G), (S, G, 2)
    ps, pxy = pred.sample[order], pred.translation[order, :2]  # by rank
    live = np.zeros(P, dtype=bool)  # within the largest threshold of some GT of its sample
    step = max(1, 2**20 // index.shape[1])  # ranks per chunk: at most ~1M distances at once
    for a in range(0, P, step):
        live[a : a + step] = xy_distance(pxy[a : a + step, None], gxy[ps[a : a + step]]).min(1) < ths.max()  # fmt: skip
    ranks = np.nonzero(live)[0]
    count = np.bincount(ps[ranks], minlength=len(index))
    by = np.argsort(ps[ranks], kind="stable")  # grouped by sample, rank order inside
    rnd = np.empty(len(ranks), dtype=np.int64)  # round = place among its sample's live ranks
    rnd[by] = np.arange(len(ranks)) - (np.cumsum(count) - count)[ps[ranks][by]]
    sched = np.argsort(rnd, kind="stable")
    cuts = np.searchsorted(rnd[sched], np.arange(rnd.max(initial=-1) + 2))
    rounds = [(ranks[sched[a:b]], ps[ranks[sched[a:b]]]) for a, b in zip(cuts[:-1], cuts[1:])]
    slot = greedy_rounds(rounds, lambda k, s: xy_distance(pxy[k, None], gxy[s]), len(index),
                         index.shape[1], ths, P)  # fmt: skip
    return order, np.where(slot >= 0, index[ps, np.maximum(slot, 0)], -1)


# ----------------------------------------------------------------------------- curves
def no_prediction_curve() -> dict:
    """The devkit's DetectionMetricData.no_predictions(): what a class without GT/TP gets."""
    one = np.ones(NELEM)
    return {"recall": np.linspace(0, 1, NELEM), "precision": np.zeros(NELEM),
            "confidence": np.zeros(NELEM), "trans_err": one, "vel_err": one.copy(),
            "scale_err": one.copy(), "orient_err": one.copy(), "attr_err": one.copy()}  # fmt: skip


def cummean(x: np.ndarray) -> np.ndarray:
    """NaN-aware running mean: all NaN -> ones; else nancumsum / count (0 while count is 0)."""
    if np.isnan(x).all():
        return np.ones(len(x))
    s = np.nancumsum(x.astype(float))
    c = np.cumsum(~np.isnan(x))
    return np.divide(s, c, out=np.zeros_like(s), where=c != 0)


def tp_errors_of_pairs(pred: BoxSet, gt: BoxSet, p: np.ndarray, g: np.ndarray, cls: int) -> dict:
    """Per-pair TP errors [K] for predictions p matched to GT g (index arrays, score order)."""
    d = pred.translation[p, :2] - gt.translation[g, :2]
    dv = pred.velocity[p] - gt.velocity[g]
    sa, sr = gt.size[g], pred.size[p]
    inter = np.prod(np.minimum(sa, sr), axis=1)
    iou = inter / (np.prod(sa, axis=1) + np.prod(sr, axis=1) - inter)
    period = np.pi if CLASSES[cls] == "barrier" else 2 * np.pi
    yaw_g, yaw_p = quaternion_yaw(gt.rotation[g]), quaternion_yaw(pred.rotation[p])
    ga = gt.attr[g]
    return {
        "trans_err": np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]),
        "vel_err": np.sqrt(dv[:, 0] * dv[:, 0] + dv[:, 1] * dv[:, 1]),
        "scale_err": 1 - iou,
        "orient_err": np.abs(angle_diff(yaw_g, yaw_p, period)),
        "attr_err": np.where(ga < 0, np.nan, 1.0 - (ga == pred.attr[p])),
    }


def curve(pred: BoxSet, gt: BoxSet, cls: int, order, gt_of_t: np.ndarray) -> dict:
    """One (class, threshold) curve on the 101-point grid, as the devkit's accumulate()."""
    npos = len(gt)
    is_tp = gt_of_t >= 0  # (P,) in score order
    if npos == 0 or not is_tp.any():
        return no_prediction_curve()
    tp = np.cumsum(is_tp).astype(float)
    fp = np.cumsum(~is_tp).astype(float)
    conf_all = pred.score[order]
    prec, rec = tp / (fp + tp), tp / float(npos)
    grid = np.linspace(0, 1, NELEM)
    out = {"recall": grid, "precision": np.interp(grid, rec, prec, right=0)}
    conf = np.interp(grid, rec, conf_all, right=0)
    out["confidence"] = conf
    ranks = np.nonzero(is_tp)[0]
    errs = tp_errors_of_pairs(pred, gt, order[ranks], gt_of_t[ranks], cls)
    tp_conf = conf_all[ranks]
    for key in ("trans_err", "vel_err", "scale_err", "orient_err", "attr_err"):
        out[key] = np.interp(conf[::-1], tp_conf[::-1], cummean(errs[key])[::-1])[::-1]
    return out


def calc_ap(c: dict) -> float:
    prec = c["precision"][round(100 * MIN_RECALL) + 1 :] - MIN_PRECISION
    prec[prec < 0] = 0
    return float(np.mean(prec)) / (1.0 - MIN_PRECISION)


def calc_tp(c: dict, key: str) -> float:
    nz = np.nonzero(c["confidence"])[0]
    last = nz[-1] if len(nz) else 0
    first = round(100 * MIN_RECALL) + 1
    return 1.0 if last < first else float(np.mean(c[key][first : last + 1]))


# ----------------------------------------------------------------------------- evaluation
def by_label(boxes: BoxSet) -> list[BoxSet]:
    """The boxes of each class, in CLASSES order, each in the boxes' order: one stable sort
    and slices (views), not one masked copy of every column per class."""
    b = boxes.take(np.argsort(boxes.label, kind="stable"))
    edges = np.searchsorted(b.label, np.arange(len(CLASSES) + 1))
    return [b.take(slice(lo, hi)) for lo, hi in zip(edges[:-1], edges[1:])]


def compute_curves(pred: BoxSet, gt: BoxSet) -> dict:
    """Curves {(class name, th): curve dict} for filtered predictions and GT."""
    curves = {}
    for c, (pc, gc) in enumerate(zip(by_label(pred), by_label(gt))):
        order, gt_of = match_class(pc, gc)
        for t, th in enumerate(DIST_THS):
            curves[(CLASSES[c], th)] = curve(pc, gc, c, order, gt_of[t])
    return curves


def summarize(curves: dict, meta: dict, eval_time: float) -> dict:
    """metrics_summary.json from the curves, key for key as the devkit's DetectionMetrics."""
    label_aps = {n: {str(th): calc_ap(curves[(n, th)]) for th in DIST_THS} for n in CLASSES}
    label_tp = {
        n: {m: float("nan") if m in FORCED_NAN.get(n, ()) else calc_tp(curves[(n, DIST_TH_TP)], m)
            for m in TP_METRICS}
        for n in CLASSES
    }  # fmt: skip
    mean_dist_aps = {n: float(np.mean(list(label_aps[n].values()))) for n in CLASSES}
    mean_ap = float(np.mean(list(mean_dist_aps.values())))
    tp_errors = {m: float(np.nanmean([label_tp[n][m] for n in CLASSES])) for m in TP_METRICS}
    tp_scores = {m: max(0.0, 1.0 - tp_errors[m]) for m in TP_METRICS}
    nds = float(MEAN_AP_WEIGHT * mean_ap + np.sum(list(tp_scores.values())))
    nds = nds / float(MEAN_AP_WEIGHT + len(tp_scores))
    return {
        "label_aps": label_aps, "mean_dist_aps": mean_dist_aps, "mean_ap": mean_ap,
        "label_tp_errors": label_tp, "tp_errors": tp_errors, "tp_scores": tp_scores,
        "nd_score": nds, "eval_time": eval_time, "cfg": config_dict(), "meta": dict(meta),
    }  # fmt: skip


def details_dict(curves: dict) -> dict:
    """metrics_details.json: {"class:th": {8 lists of 101 floats}}."""
    return {f"{n}:{th}": {k: curves[(n, th)][k].tolist() for k in DETAIL_KEYS}
            for n in CLASSES for th in DIST_THS}  # fmt: skip


def filtered(gt: GroundTruth, pred: BoxSet) -> tuple[BoxSet, BoxSet]:
    """Apply the official filter to both sides -> (pred, gt boxes)."""
    return pred.take(keep_mask(pred, gt)), gt.boxes.take(keep_mask(gt.boxes, gt))


def evaluate_with_details(gt, results) -> tuple[dict, dict]:
    """Like `evaluate`, also returning metrics_details.json's dict."""
    gt = gt if isinstance(gt, GroundTruth) else load_gt(gt)
    pred, meta = load_submission(results, gt)
    start = time.time()
    p, g = filtered(gt, pred)
    curves = compute_curves(p, g)
    summary = summarize(curves, meta, time.time() - start)
    if len(pred) == 0 or len(gt.boxes) == 0:
        summary["note"] = NO_BOX_NOTE
    return summary, details_dict(curves)


def evaluate(gt, results) -> dict:
    """The official nuScenes detection metric.

    gt: GT.json path, its loaded dict (docs/design.md, "5. Public API"), or a GroundTruth; results: a
    submission path or dict ({"meta", "results": {token: [box]}}). Returns the dict of
    metrics_summary.json: label_aps, mean_dist_aps, mean_ap, label_tp_errors, tp_errors,
    tp_scores, nd_score, eval_time, cfg, meta (+ ``note`` where the devkit would crash).
    """
    return evaluate_with_details(gt, results)[0]
