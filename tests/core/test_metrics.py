import math

import pytest

from napari_vlfe.core.metrics import contrast_ratio, format_contrast


def test_one_rule_for_unlit_cases():
    assert contrast_ratio(2.0, 0.5) == 4.0
    assert contrast_ratio(1.0, 0.0) == math.inf  # E lit, N dark
    assert contrast_ratio(0.0, 0.0) == 0.0  # nothing lit: no contrast, not infinite
    assert contrast_ratio(0.0, 3.0) == 0.0
    assert format_contrast(math.inf) == "inf (N dark)" and format_contrast(0.0) == "0 (E dark)"
    assert format_contrast(4.0) == "4.000"


@pytest.mark.parametrize("e, n", [(float("nan"), 1.0), (1.0, float("inf")), (-1.0, 1.0), (1.0, -0.5)])
def test_not_amounts_of_light_are_refused(e, n):
    with pytest.raises(ValueError, match="finite and >= 0"):
        contrast_ratio(e, n)
