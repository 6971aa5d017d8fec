"""The wheel carries the top-level ``sample_data/`` inside the package, as ``napari_vlfe/sample_data``.

The repository keeps the samples a user opens at its top level (the project's layout); an installed
package must still find them next to its code, so the build copies them in. All other metadata is in
``pyproject.toml``. An editable install reads the checkout's folder instead
(``napari_vlfe._paths.sample_data_dir``).
"""

import re
import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

SAMPLES = Path(__file__).resolve().parent / "sample_data"


class build_py_with_samples(build_py):
    """build_py, then ``sample_data/`` copied whole into the built package (stale copies replaced)."""

    def run(self):
        super().run()
        if not self.editable_mode:
            target = Path(self.build_lib) / "napari_vlfe" / "sample_data"
            shutil.rmtree(target, ignore_errors=True)
            shutil.copytree(SAMPLES, target)

    def get_outputs(self, include_bytecode=True):
        outputs = super().get_outputs(include_bytecode)
        if not self.editable_mode:
            target = Path(self.build_lib) / "napari_vlfe" / "sample_data"
            outputs += [str(target / p.relative_to(SAMPLES)) for p in SAMPLES.rglob("*") if p.is_file()]
        return outputs


def readme_for_an_index_page() -> str:
    """README.md with its images (relative links, which an index page such as PyPI's cannot show)
    replaced by their captions and where the image lies in the source distribution."""
    text = (Path(__file__).resolve().parent / "README.md").read_text(encoding="utf-8")
    return re.sub(r"!\[([^\]]*)\]\(((?!https?://)[^)]+)\)", r"*[image: \1 (`\2` in the source distribution)]*", text)


setup(cmdclass={"build_py": build_py_with_samples}, long_description=readme_for_an_index_page(),
      long_description_content_type="text/markdown")
