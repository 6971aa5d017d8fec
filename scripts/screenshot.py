"""Screenshot of the napari window with the plugin at work on the GUV sample (for the README).

Runs the widgets as a user would: open the GUV sample, calibrate, reconstruct, and show the z-stack
with the step widgets docked. Needs a display; without one it starts Xvfb (pyvirtualdisplay).
Usage: ``.venv/bin/python scripts/screenshot.py docs/images/napari-vlfe-window.png``
"""

import os
import sys
from pathlib import Path


def main(target: str) -> None:
    display = None
    if not os.environ.get("DISPLAY"):
        from pyvirtualdisplay import Display

        display = Display(visible=False, size=(1600, 1000))
        display.start()
    try:
        import napari
        from qtpy.QtWidgets import QApplication

        from napari_vlfe._paths import sample_data_dir
        from napari_vlfe.widgets._imaging import CalibrationWidget, ReconstructionWidget

        viewer = napari.Viewer(show=True)
        viewer.window.resize(1500, 950)
        calibration = CalibrationWidget(viewer)
        viewer.window.add_dock_widget(calibration, name="1 Light-field import and calibration")
        calibration.raw_file.value = sample_data_dir() / "guv" / "Lightfield_GUVExperim1.tif"
        calibration.open_file()

        def wait(widget):
            app = QApplication.instance()
            while widget.cancel_button.enabled:
                app.processEvents()

        calibration._start()
        wait(calibration)
        reconstruction = ReconstructionWidget(viewer)
        viewer.window.add_dock_widget(reconstruction, name="2 Focal stack and deconvolution", tabify=True)
        reconstruction.lightfield_layer.reset_choices()
        reconstruction.lightfield_layer.value = viewer.layers["perspective views"]
        reconstruction.z_min.value, reconstruction.z_max.value, reconstruction.dz.value = -7.0, 7.0, 1.0
        reconstruction.supersample.value = 2
        reconstruction._start()
        wait(reconstruction)
        from napari_vlfe.widgets._annotation import AnnotationWidget

        annotation = AnnotationWidget(viewer)
        viewer.window.add_dock_widget(annotation, name="3 E/N/O annotation", tabify=True)
        for layer in list(viewer.layers):
            layer.visible = layer.name == "z-stack"
        zstack = viewer.layers["z-stack"]
        zstack.colormap = "magma"
        zstack.contrast_limits = (0, float(zstack.data.max()) * 0.8)
        viewer.dims.set_point(viewer.dims.ndim - 3, 1.0)
        viewer.reset_view()
        for _ in range(20):
            QApplication.instance().processEvents()
        Path(target).parent.mkdir(parents=True, exist_ok=True)
        viewer.window.screenshot(path=target, canvas_only=False)
        viewer.close()
        print(f"wrote {target}")
    finally:
        if display is not None:
            display.stop()


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "docs/images/napari-vlfe-window.png")
