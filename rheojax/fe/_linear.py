"""The choice of linear-solver backend: banded (block-tridiagonal, pure JAX) or sparse
direct (PARDISO on the host), and the rule of :class:`AutoLinear`.

Both backends share one interface (:class:`rheojax.fe._linalg.BandedLayout`,
:class:`rheojax.fe._sparse.SparseLayout`): a matrix is a tuple of arrays in the
layout's form, factorised for a constraint mask, solved and differentiated.

The banded factorisation costs about nb·b³ operations (nb blocks of the half-bandwidth
b); its solves are cheap, in-graph products. The sparse one grows with the fill of a
nested-dissection ordering, far below nb·b³ in 3D and on large 2D meshes, but each
solve is a host call. "auto" therefore keeps the band where its factorisation is small
and takes the sparse solver beyond.
"""

from __future__ import annotations

import equinox as eqx
import numpy as np

from ._linalg import BandedCholesky, BandedLayout, BandedLU, banded_layout
from ._pardiso import available
from ._sparse import SparseFactor, SparseLayout, sparse_layout

__all__ = [
    "LinearSolver",
    "Banded",
    "Sparse",
    "AutoLinear",
    "LINEAR",
    "linear_from",
    "Layout",
    "Factor",
    "build_layout",
]

Layout = BandedLayout | SparseLayout
Factor = BandedCholesky | BandedLU | SparseFactor


class LinearSolver(eqx.Module):
    """A linear-solver backend choice (``[solver] linear`` in a scenario file)."""

    name = "abstract"

    def choose(self, layout: BandedLayout) -> tuple[str, str]:
        """(backend name, why) for a pattern with this band layout."""
        raise NotImplementedError


class Banded(LinearSolver):
    """Block-tridiagonal Cholesky/LU after reverse Cuthill–McKee: pure JAX (jit, vmap,
    autodiff in-graph, accelerators); memory nb·b², time nb·b³."""

    name = "banded"

    def choose(self, layout: BandedLayout) -> tuple[str, str]:
        return "banded", "chosen (linear = 'banded')"


class Sparse(LinearSolver):
    """Sparse direct (MKL PARDISO, METIS ordering) on the host through
    ``jax.pure_callback``; needs the ``sparse`` extra (pypardiso)."""

    name = "sparse"

    def choose(self, layout: BandedLayout) -> tuple[str, str]:
        return "sparse", "chosen (linear = 'sparse')"


class AutoLinear(LinearSolver):
    """Banded while its factorisation costs at most ``max_band_work`` (nb·b³), sparse
    beyond where pypardiso is installed (banded otherwise)."""

    name = "auto"
    max_band_work: float = eqx.field(static=True, default=1e8)

    def choose(self, layout: BandedLayout) -> tuple[str, str]:
        work = float(layout.nb) * float(layout.b) ** 3
        size = f"band {layout.nb} blocks of {layout.b}, factorisation ~{work:.1e} flops"
        if work <= self.max_band_work:
            return "banded", f"auto: {size} <= {self.max_band_work:.0e}"
        if not available():
            return "banded", f"auto: {size}, but pypardiso is not installed (pip install -e '.[sparse]')"
        return "sparse", f"auto: {size} > {self.max_band_work:.0e}"


LINEAR: dict[str, type[LinearSolver]] = {"auto": AutoLinear, "banded": Banded, "sparse": Sparse}


def linear_from(value: str | LinearSolver) -> LinearSolver:
    """A :class:`LinearSolver` from itself or its name."""
    if isinstance(value, LinearSolver):
        return value
    if isinstance(value, str) and value in LINEAR:
        return LINEAR[value]()
    raise ValueError(f"linear must be one of {sorted(LINEAR)} (or a rheojax LinearSolver), got {value!r}")


def build_layout(choice: LinearSolver, rows: np.ndarray, cols: np.ndarray, n_dof: int, dim: int) -> tuple[Layout, str]:
    """The layout of the backend ``choice`` picks for the pattern, and why."""
    band = banded_layout(rows, cols, n_dof, dim)
    name, why = choice.choose(band)
    if name == "sparse":
        return sparse_layout(rows, cols, n_dof, dim), why
    return band, why
