"""What each local feature adds to a BOW classifier's score (thesis fig. 5.5).

For BOW the score of classifier j on image q is sum_k q_k w_k with
q_k = n_k idf_k / Z (tf-idf, Z the L2 norm), so the contribution of one
feature of word k is idf_k w_k / Z: green circles for positive contributions,
red for negative, with the area proportional to the contribution.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def feature_contributions(encoder, descriptors: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Per-feature contribution to w . x of an image with these descriptors."""
    words = encoder.vocabulary.assign(descriptors)
    weight = encoder.idf_[words]
    counts = np.bincount(words, minlength=encoder.n_words).astype(np.float64)
    z = np.linalg.norm(counts * encoder.idf_)
    return weight * w[words] / max(z, 1e-12)


def contribution_figure(panels: list[tuple[np.ndarray, np.ndarray, np.ndarray, str]],
                        path: Path) -> Path:
    """Panels of (image, keypoints, contributions, title) side by side."""
    from perloc.evaluate.figures import plt, save_figure

    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.6))
    axes = np.atleast_1d(axes)
    top = max((np.abs(c).max() for _, _, c, _ in panels if len(c)), default=1.0) or 1.0
    for ax, (image, kp, c, title) in zip(axes, panels, strict=True):
        rgb = cv2.cvtColor(image, cv2.COLOR_BGR2RGB) if image.ndim == 3 else image
        ax.imshow(rgb, cmap="gray")
        keep = np.abs(c) > 0.02 * top
        sizes = 400 * np.abs(c[keep]) / top  # marker area proportional to the contribution
        colours = np.where(c[keep] > 0, "lime", "red")
        ax.scatter(kp[keep, 0], kp[keep, 1], s=sizes, facecolors="none", edgecolors=colours,
                   linewidths=1.0)
        ax.set_title(f"{title}\nscore {c.sum():+.3f}", fontsize=8)
        ax.axis("off")
    return save_figure(fig, path)
