"""Segmenting objects in a z-stack and turning a selection into E/N/O labels (paper Fig. 2, step 4)."""

from __future__ import annotations

import numpy as np

from napari_vlfe.core.labels import LABEL_E, LABEL_N, LABEL_O

__all__ = ["segment_objects", "classify_objects"]


def segment_objects(zstack, threshold: float | None = None, min_voxels: int = 4) -> np.ndarray:
    """Connected bright objects of a z-stack, int32 labels (0 = background, 1..K objects).

    Parameters
    ----------
    zstack : ndarray (Z, Y, X)
    threshold : float, optional
        Intensity above which a voxel belongs to an object; default Otsu's threshold
        (scikit-image ``threshold_otsu``).
    min_voxels : int
        Smaller components are dropped (noise); objects are renumbered by decreasing total intensity.
    """
    from skimage.filters import threshold_otsu
    from skimage.measure import label

    data = np.asarray(zstack, dtype=np.float32)
    if data.ndim != 3:
        raise ValueError(f"zstack must be 3D (Z, Y, X), got shape {data.shape}")
    if not np.all(np.isfinite(data)):
        raise ValueError("zstack contains NaN or inf")
    if np.ptp(data) == 0:
        return np.zeros(data.shape, dtype=np.int32)
    if threshold is None:
        threshold = float(threshold_otsu(data))
    components = label(data > threshold, connectivity=1)
    n = int(components.max())
    if n == 0:
        return components.astype(np.int32)
    sizes = np.bincount(components.ravel(), minlength=n + 1)
    mass = np.bincount(components.ravel(), weights=data.ravel(), minlength=n + 1)
    keep = [k for k in range(1, n + 1) if sizes[k] >= min_voxels]
    keep.sort(key=lambda k: -mass[k])
    relabel = np.zeros(n + 1, dtype=np.int32)
    relabel[keep] = np.arange(1, len(keep) + 1, dtype=np.int32)
    return relabel[components]


def classify_objects(objects: np.ndarray, excite=(), spare=()) -> np.ndarray:
    """uint8 E/N/O labels from object ids: ``excite`` ids become E, ``spare`` ids N, the rest O."""
    objects = np.asarray(objects)
    excite, spare = set(int(i) for i in excite), set(int(i) for i in spare)
    if excite & spare:
        raise ValueError(f"objects {sorted(excite & spare)} are both in excite and spare")
    present = set(np.unique(objects).tolist()) - {0}
    missing = (excite | spare) - present
    if missing:
        raise ValueError(f"object ids {sorted(missing)} are not in the segmentation (ids present: 1..{max(present, default=0)})")
    labels = np.full(objects.shape, LABEL_O, dtype=np.uint8)
    labels[np.isin(objects, list(excite))] = LABEL_E
    labels[np.isin(objects, list(spare))] = LABEL_N
    return labels
