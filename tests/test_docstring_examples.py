"""The Examples in the public docstrings run, and say what they show (doctest)."""

import doctest
import inspect

import pytest

import napari_vlfe.core

#: the public algorithms whose docstrings must carry runnable Examples and References
ALGORITHMS = ("calibrate_lenslet_grid", "decode_lightfield", "focal_stack", "focal_stack_psf", "richardson_lucy",
              "reconstruct", "wave_lightfield_psf", "raycast_masks", "transport_matrix", "sart", "projected_fista",
              "dose_mask", "open_field_dose", "compute_mask", "simulate", "gray_code_patterns", "project_volume",
              "richardson_lucy_loop")


def _with_examples():
    for name in napari_vlfe.core.__all__:
        obj = getattr(napari_vlfe.core, name)
        if (inspect.isfunction(obj) or inspect.isclass(obj)) and ">>>" in (obj.__doc__ or ""):
            yield name


@pytest.mark.parametrize("name", ALGORITHMS)
def test_each_public_algorithm_has_examples_and_references(name):
    doc = inspect.getdoc(getattr(napari_vlfe.core, name))
    assert "Examples\n--------" in doc and ">>>" in doc, name
    assert "References\n----------" in doc and ".. [1]" in doc, name


@pytest.mark.parametrize("name", sorted(_with_examples()))
def test_the_examples_run(name):
    obj = getattr(napari_vlfe.core, name)
    finder = doctest.DocTestFinder(recurse=False)
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    tests = finder.find(obj, name, globs={"__name__": obj.__module__, **vars(inspect.getmodule(obj))})
    assert tests and tests[0].examples
    for test in tests:
        runner.run(test)
    assert runner.summarize(verbose=False).failed == 0
