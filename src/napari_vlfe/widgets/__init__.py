"""napari widgets: one per pipeline step, thin (parameters in, one core call, layers out)."""
