"""The example notebook executes top to bottom."""

from pathlib import Path

import pytest
from conftest import execute_notebook

NB = Path(__file__).parents[1] / "notebooks" / "fit_experiment.ipynb"


@pytest.mark.extended  # ~3 min
def test_notebook_executes():
    outputs = execute_notebook(NB)
    assert "four-step" in outputs and "FE route" in outputs
