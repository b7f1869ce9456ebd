"""Confuser suppression (Knopp, Sivic, Pajdla, ECCV 2010), the BOW baseline of thesis table 5.1.

Each database image loses the local features that frequently appear at
far-away places, so that it stops attracting queries from elsewhere. Our
reading of the method, with the thesis' parameters t = 3.5 and w = 70:

1. the image's far-away confusers are its ``neighbours`` most similar database
   images (raw tf-idf) farther than ``radius`` metres (the hard negatives of
   :mod:`perloc.learn.negatives`);
2. each feature counts the confusers that contain its visual word;
3. the counts are averaged over the features in a w x w pixel window around
   each feature (confusing features come in spatially localised groups:
   trees, road marks, shop signs), with a box filter over the image;
4. features whose window average exceeds t are removed and the image's BOW is
   recomputed from the rest, with the database's idf weights.

Queries are not changed; the suppressed database is ranked by the raw score.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import scipy.sparse as sp

from perloc.learn.negatives import NegativeConfig, mine_negatives


def window_means(keypoints: np.ndarray, values: np.ndarray, window: float) -> np.ndarray:
    """Mean of ``values`` over the features inside the w x w box centred on each feature."""
    if len(values) == 0:
        return np.zeros(0)
    xy = np.floor(np.asarray(keypoints)[:, :2]).astype(np.int64)
    xy -= xy.min(axis=0)
    w, h = xy.max(axis=0) + 1
    total = np.zeros((h, w), np.float64)
    count = np.zeros((h, w), np.float64)
    np.add.at(total, (xy[:, 1], xy[:, 0]), values)
    np.add.at(count, (xy[:, 1], xy[:, 0]), 1.0)
    size = max(1, int(round(window)) | 1)  # odd, so that the box is centred on the feature
    box = {"ksize": (size, size), "normalize": False, "borderType": cv2.BORDER_CONSTANT}
    total = cv2.boxFilter(total, -1, **box)
    count = cv2.boxFilter(count, -1, **box)
    return total[xy[:, 1], xy[:, 0]] / np.maximum(count[xy[:, 1], xy[:, 0]], 1.0)


@dataclass
class ConfuserSuppression:
    """``fit(encoder, words, keypoints, matrix, positions)`` gives ``matrix_``, the database
    without its confusing features, and ``removed_``, the fraction removed per image."""

    threshold: float = 3.5  # t: confusers per feature, averaged over the window
    window: float = 70.0  # w: pixels
    neighbours: int = 20  # far-away images each database image is compared with
    radius: float = 200.0  # metres: what "far away" means

    def fit(self, encoder, words: list[np.ndarray], keypoints: list[np.ndarray],
            matrix: sp.csr_matrix, positions: np.ndarray) -> ConfuserSuppression:
        if not (len(words) == len(keypoints) == matrix.shape[0] == len(positions)):
            raise ValueError("confuser suppression: one word list, keypoint list, BOW row "
                             "and position per database image")
        matrix = sp.csr_matrix(matrix)
        far = mine_negatives(matrix, positions, NegativeConfig(radius=self.radius,
                                                               count=self.neighbours))
        kept, removed = [], np.zeros(len(words))
        for j, (w, kp) in enumerate(zip(words, keypoints, strict=True)):
            rows = far[j][far[j] >= 0]
            present = np.bincount(matrix[rows].indices, minlength=matrix.shape[1])
            confusion = window_means(kp, present[w].astype(np.float64), self.window)
            keep = confusion <= self.threshold
            kept.append(w[keep])
            removed[j] = 1.0 - keep.mean() if len(w) else 0.0
        self.matrix_ = encoder.transform(kept)
        self.removed_ = removed
        return self
