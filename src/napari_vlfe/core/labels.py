"""The classes of an E/N/O label volume (DESIGN.md): 0 = O (ignore), 1 = E (excite), 2 = N (do not excite).

Plain integers in a module of their own, so that whatever reads or shows labels (the npe2 reader and
layers, the session files, the widgets) can name the classes without loading the ray-cast kernels.
"""

import numpy as np

__all__ = ["LABEL_O", "LABEL_E", "LABEL_N", "CLASSES", "CLASS_CODES", "CLASS_RGBA", "check_labels"]

#: the label values of O (ignore), E (excite) and N (do not excite)
LABEL_O, LABEL_E, LABEL_N = 0, 1, 2
#: the one-letter name of each class value
CLASSES = {LABEL_O: "O", LABEL_E: "E", LABEL_N: "N"}
#: the value of each class letter (scene files name classes by letter)
CLASS_CODES = {name: value for value, name in CLASSES.items()}
#: the colour of each class (RGBA 0-255; O transparent): napari's layers and NGFF image-label metadata
CLASS_RGBA = {LABEL_O: (0, 0, 0, 0), LABEL_E: (255, 48, 48, 255), LABEL_N: (48, 128, 255, 255)}


def check_labels(labels, grid) -> np.ndarray:
    """Validate a label volume against its grid (anything with a ``shape``, a ``VolumeGrid`` above all);
    returns it as a C-contiguous uint8 array. Values outside 0, 1, 2 are refused, never wrapped."""
    labels = np.asarray(labels)
    if labels.shape != grid.shape:
        raise ValueError(f"labels have shape {labels.shape}; expected the volume grid's shape {grid.shape}")
    if not (np.issubdtype(labels.dtype, np.integer) or labels.dtype == bool):
        raise ValueError(f"labels must be integers 0 (O), 1 (E), 2 (N); got dtype {labels.dtype}")
    if labels.size and (labels.min() < 0 or labels.max() > 2):
        bad = np.unique(labels[(labels < 0) | (labels > 2)])[:5]
        raise ValueError(f"labels must be 0 (O), 1 (E) or 2 (N); found {bad.tolist()} (they are never wrapped to fit)")
    return np.ascontiguousarray(labels, dtype=np.uint8)
