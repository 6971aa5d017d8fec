"""napari-vlfe: volumetric light-field excitation (Schedl & Bimber, Sci. Rep. 2016) for napari."""

__version__ = "0.1.0"

from napari_vlfe._paths import sample_data_dir  # noqa: E402

__all__ = ["__version__", "sample_data_dir"]
