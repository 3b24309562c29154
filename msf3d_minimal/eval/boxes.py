"""The metric's box containers: every box of a submission or GT as flat numpy columns.

Boxes are nuScenes global boxes: translation [x, y, z] (center, m), size [w, l, h] (m),
rotation [w, x, y, z], velocity [vx, vy] (m/s). Rows keep the official tool's order (sample by
sample, each sample's boxes in list order), since that order decides score ties.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np


@dataclass
class BoxSet:
    """Boxes of many samples, flattened. N boxes, S samples.

    tokens: list of S sample tokens (evaluation order); sample: int64 [N] index into tokens;
    translation [N, 3], size [N, 3], rotation [N, 4] (w, x, y, z), velocity [N, 2] float64;
    label int64 [N] (index into CLASSES); score float64 [N] (-1 for GT); attr int64 [N]
    (index into ATTRIBUTES, -1 for ''); num_pts int64 [N] (-1 when unknown, as for predictions).
    """

    tokens: list
    sample: np.ndarray
    translation: np.ndarray
    size: np.ndarray
    rotation: np.ndarray
    velocity: np.ndarray
    label: np.ndarray
    score: np.ndarray
    attr: np.ndarray
    num_pts: np.ndarray

    def __len__(self) -> int:
        return len(self.label)

    def take(self, mask_or_index: np.ndarray | slice) -> BoxSet:
        """The subset of rows selected by a bool mask, index array or slice (same samples)."""
        m = mask_or_index
        return BoxSet(
            self.tokens, self.sample[m], self.translation[m], self.size[m], self.rotation[m],
            self.velocity[m], self.label[m], self.score[m], self.attr[m], self.num_pts[m],
        )  # fmt: skip

    @staticmethod
    def concat(parts: list[BoxSet]) -> BoxSet:
        """The rows of ``parts`` (at least one) in order, as one BoxSet over their joined
        sample lists."""
        assert parts, "BoxSet.concat needs at least one part"
        first_sample = np.cumsum([0] + [len(p.tokens) for p in parts[:-1]])
        columns = [f.name for f in fields(BoxSet)][2:]  # (after tokens, sample)
        return BoxSet(
            [t for p in parts for t in p.tokens],
            np.concatenate([p.sample + s for p, s in zip(parts, first_sample)]),
            *(np.concatenate([getattr(p, c) for p in parts]) for c in columns),
        )


@dataclass
class GroundTruth:
    """GT boxes plus what the official tool reads from the database for every sample.

    boxes: BoxSet (score -1); ego: float64 [S, 3] translation of the key-frame LIDAR_TOP ego
    pose; racks: BoxSet of the bicycle racks (only sample, translation, size, rotation are
    used); meta: GT.json meta (``split``, ``custom_split``: when true, predictions are taken in
    the GT's sample order and extra tokens are ignored, as the devkit does for custom splits).
    """

    boxes: BoxSet
    ego: np.ndarray
    racks: BoxSet
    meta: dict

    @property
    def tokens(self) -> list:
        return self.boxes.tokens
