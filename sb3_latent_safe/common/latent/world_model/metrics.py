"""Held-out diagnostics of the world model: ROC-AUC of the cost head, IoU of a reconstructed layer."""

import numpy as np
import numpy.typing as npt

__all__ = ["binary_iou", "roc_auc"]


def roc_auc(scores: npt.ArrayLike, labels: npt.ArrayLike) -> float:
    """
    Area under the ROC curve: the probability that a random positive scores above a random negative (ties count
    one half), computed from ranks (Mann-Whitney U).

    :param scores: ``(N,)`` predicted scores, e.g. ``P(cost = 1)``
    :param labels: ``(N,)`` binary labels
    :return: the AUC, or ``nan`` if the labels hold only one class
    """
    scores = np.asarray(scores, dtype=np.float64).ravel()
    positive = np.asarray(labels).ravel() > 0.5
    if scores.shape != positive.shape:
        raise ValueError(f"scores and labels must have the same size, got {scores.shape} and {positive.shape}")
    n_pos = int(positive.sum())
    n_neg = len(positive) - n_pos
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    order = np.argsort(scores, kind="mergesort")
    sorted_scores = scores[order]
    ranks = np.empty(len(scores), dtype=np.float64)
    ranks[order] = np.arange(1, len(scores) + 1)
    # ties share the mean of their ranks
    _, first, counts = np.unique(sorted_scores, return_index=True, return_counts=True)
    for start, count in zip(first[counts > 1], counts[counts > 1], strict=True):
        ranks[order[start : start + count]] = start + (count + 1) / 2.0
    u_statistic = ranks[positive].sum() - n_pos * (n_pos + 1) / 2.0
    return float(u_statistic / (n_pos * n_neg))


def binary_iou(prediction: npt.ArrayLike, target: npt.ArrayLike) -> float:
    """
    Intersection over union of two boolean masks, pooled over every element (all frames together).

    :param prediction: predicted mask, e.g. ``reconstruction[:, 2] > 127`` for the vehicle layer
    :param target: true mask, same shape
    :return: the IoU, or ``nan`` if both masks are empty
    """
    prediction = np.asarray(prediction, dtype=bool)
    target = np.asarray(target, dtype=bool)
    if prediction.shape != target.shape:
        raise ValueError(f"prediction and target must have the same shape, got {prediction.shape} and {target.shape}")
    union = int((prediction | target).sum())
    if union == 0:
        return float("nan")
    return float((prediction & target).sum() / union)
