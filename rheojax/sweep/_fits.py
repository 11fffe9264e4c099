"""A batch of FE-route fits (:func:`rheojax.estimate.fit_fe`), one per experiment (every
sample of a production line, a specimen series), in this process or on an executor:
each fit is one task, run where a worker is free; the fits come back in order, a fit
that fails is reported and the others are kept."""

from __future__ import annotations

import sys
import warnings
from collections.abc import Sequence
from typing import Any

from ..estimate._fe_fit import FEFit, fit_fe
from ..io._experiment import Experiment
from ._executors import as_finished
from ._sweep import SweepWarning

__all__ = ["fit_many"]


def _one_fit(index: Any, experiments: Sequence[Experiment], kwargs: dict) -> list[FEFit]:
    """A worker's task: the fit of ``experiments[index]`` (a one-member chunk)."""
    import numpy as np

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the caller gets the fit's warnings with the fit
        return [fit_fe(experiments[int(np.ravel(index)[0])], **kwargs)]


def fit_many(
    experiments: Sequence[Experiment],
    *,
    executor: Any | None = None,
    progress: bool | None = None,
    **kwargs: Any,
) -> list[FEFit | None]:
    """``fit_fe(experiment, **kwargs)`` for every experiment, in order.

    ``executor``: a Dask ``distributed.Client`` or a
    :class:`concurrent.futures.Executor` (each fit is one task; the experiments go to
    the workers once); None fits them here, one after another. A fit that raises is
    None in the list and named in a :class:`SweepWarning`; each fit's own warnings are
    in its ``FEFit.warnings``."""
    import numpy as np

    exps = list(experiments)
    if not exps or not all(isinstance(e, Experiment) for e in exps):
        raise TypeError("fit_many takes a non-empty sequence of Experiments")
    if progress is None:
        progress = len(exps) > 1 and sys.stderr.isatty()
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(exps), desc="fits", unit="fit")
    results: list[FEFit | None] = [None] * len(exps)
    errors: dict[int, str] = {}

    task = (_one_fit, (exps, kwargs), {})
    for k, get in as_finished(executor, task, range(len(exps)), lambda k: np.array([k])):
        try:
            results[k] = get()[0]
        except Exception as e:  # noqa: BLE001 - reported, not fatal
            errors[k] = f"{type(e).__name__}: {e}"
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    if errors:
        shown = "; ".join(f"{k}: {m}" for k, m in sorted(errors.items())[:5])
        warnings.warn(f"{len(errors)} of {len(exps)} fits failed ({shown})", SweepWarning, stacklevel=2)
    return results
