"""napari widgets: one per pipeline step, thin (parameters in, one core call, layers out), shown
together as the tabs of one workspace dock (``_workspace``)."""
