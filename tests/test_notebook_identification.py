"""The identification notebook (a joint fit driven by optax, a two-layer body)
executes top to bottom and reports both fits. (Its own file: xdist gives whole files to
a worker, and the two notebooks are the suite's longest single tests.)"""

from pathlib import Path

import pytest
from conftest import execute_notebook

NB = Path(__file__).parents[1] / "notebooks" / "identification_pipeline.ipynb"


@pytest.mark.extended  # ~10 min alone (two FE fits through many simulations)
def test_identification_notebook_executes():
    outputs = execute_notebook(NB)
    for text in ("L-BFGS:", "Levenberg-Marquardt:", "E1[1] top", "error / s.e."):
        assert text in outputs, text
