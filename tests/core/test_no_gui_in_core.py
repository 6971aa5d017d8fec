import subprocess
import sys


def test_core_imports_no_qt_and_no_napari():
    code = ("import sys, napari_vlfe.core, napari_vlfe.device.protocol, napari_vlfe.device.driver; "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('napari', 'qtpy', 'PyQt6', 'PyQt5', 'PySide6')]; "
            "print(bad); raise SystemExit(1 if bad else 0)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr
