"""The choice of linear-solver backend: banded (block-tridiagonal, pure JAX), sparse
direct (PARDISO on the host) or iterative (Krylov with algebraic multigrid on the
host), and the rule of :class:`AutoLinear`.

The backends share one interface (:class:`rheojax.fe._linalg.BandedLayout`,
:class:`rheojax.fe._sparse.SparseLayout`, :class:`rheojax.fe._iterative.IterativeLayout`):
a matrix is a tuple of arrays in the layout's form, factorised for a constraint mask,
solved and differentiated.

The banded factorisation costs about nb·b³ operations (nb blocks of the half-bandwidth
b); its solves are cheap, in-graph products. The sparse one grows with the fill of a
nested-dissection ordering, far below nb·b³ in 3D and on large 2D meshes, but each
solve is a host call. "auto" therefore keeps the band where its factorisation is small
and takes the sparse solver beyond, until the direct factor no longer fits in memory;
there the iterative one, whose memory is a small multiple of the matrix, takes over.
"""

from __future__ import annotations

import equinox as eqx
import numpy as np

from .._resources import available_memory, sparse_bytes
from . import _amg, _pardiso
from ._iterative import IterativeLayout, iterative_layout
from ._linalg import BandedCholesky, BandedLayout, BandedLU, banded_layout
from ._sparse import SparseFactor, SparseLayout, sparse_layout

__all__ = [
    "LinearSolver",
    "Banded",
    "Sparse",
    "Iterative",
    "AutoLinear",
    "LINEAR",
    "linear_from",
    "Layout",
    "Factor",
    "build_layout",
]

Layout = BandedLayout | SparseLayout | IterativeLayout
Factor = BandedCholesky | BandedLU | SparseFactor


class LinearSolver(eqx.Module):
    """A linear-solver backend choice (``[solver] linear`` in a scenario file)."""

    name = "abstract"

    def choose(self, layout: BandedLayout, dim: int) -> tuple[str, str]:
        """(backend name, why) for a pattern with this band layout in ``dim`` dimensions."""
        raise NotImplementedError


class Banded(LinearSolver):
    """Block-tridiagonal Cholesky/LU after reverse Cuthill–McKee: pure JAX (jit, vmap,
    autodiff in-graph, accelerators); memory nb·b², time nb·b³."""

    name = "banded"

    def choose(self, layout: BandedLayout, dim: int) -> tuple[str, str]:
        return "banded", "chosen (linear = 'banded')"


class Sparse(LinearSolver):
    """Sparse direct (MKL PARDISO, METIS ordering) on the host through
    ``jax.pure_callback``; needs the ``sparse`` extra (pypardiso)."""

    name = "sparse"

    def choose(self, layout: BandedLayout, dim: int) -> tuple[str, str]:
        return "sparse", "chosen (linear = 'sparse')"


class Iterative(LinearSolver):
    """Conjugate gradients (GMRES for nonsymmetric matrices) preconditioned by
    smoothed-aggregation algebraic multigrid with the rigid-body modes (pyamg), on the
    host through ``jax.pure_callback``; needs the ``iterative`` extra (pyamg). Memory: a
    small multiple of the matrix, for meshes whose direct factor does not fit.

    Attributes:
        rtol: the relative residual ‖b - A x‖ / ‖b‖ every solve reaches.
        maxiter: the most Krylov iterations of one solve (beyond: NaN, and the step or
            Newton solve that asked fails as a failed factorisation would).
    """

    name = "iterative"
    rtol: float = eqx.field(static=True, default=1e-10)
    maxiter: int = eqx.field(static=True, default=1000)

    def __check_init__(self):
        if not 0.0 < self.rtol < 1.0:
            raise ValueError(f"Iterative.rtol must lie in (0, 1), got {self.rtol}")
        if self.maxiter < 1:
            raise ValueError(f"Iterative.maxiter must be at least 1, got {self.maxiter}")

    def choose(self, layout: BandedLayout, dim: int) -> tuple[str, str]:
        return "iterative", f"chosen (linear = 'iterative', rtol {self.rtol:.0e})"


class AutoLinear(LinearSolver):
    """Banded while its factorisation costs at most ``max_band_work`` (nb·b³); beyond,
    sparse direct where pypardiso is installed and its factorisations fit in
    ``max_direct_bytes`` (None: half the memory available when the scenario is built),
    iterative beyond that where pyamg is installed; banded where neither is."""

    name = "auto"
    max_band_work: float = eqx.field(static=True, default=1e8)
    max_direct_bytes: float | None = eqx.field(static=True, default=None)

    def choose(self, layout: BandedLayout, dim: int) -> tuple[str, str]:
        work = float(layout.nb) * float(layout.b) ** 3
        size = f"band {layout.nb} blocks of {layout.b}, factorisation ~{work:.1e} flops"
        if work <= self.max_band_work:
            return "banded", f"auto: {size} <= {self.max_band_work:.0e}"
        limit = self.max_direct_bytes
        if limit is None:
            avail = available_memory()
            limit = float("inf") if avail is None else 0.5 * avail
        need = _direct_bytes(layout.n_dof, dim)
        direct = f"a direct factor ~{need / 1e9:.2g} GB"
        direct_here = _pardiso.available()
        if direct_here and need <= limit:
            return "sparse", f"auto: {size} > {self.max_band_work:.0e}; {direct} <= {limit / 1e9:.2g} GB"
        if _amg.available():
            why = f"{direct} > {limit / 1e9:.2g} GB" if direct_here else "pypardiso is not installed"
            return "iterative", f"auto: {size} > {self.max_band_work:.0e}; {why}"
        if _pardiso.available():
            return "sparse", f"auto: {size}; {direct}, but pyamg is not installed (pip install -e '.[iterative]')"
        return "banded", f"auto: {size}, but pypardiso is not installed (pip install -e '.[sparse]')"


def _direct_bytes(n_dof: int, dim: int) -> float:
    # the direct backend's factorisations (its pool keeps several) from the fill bound
    return 4.0 * sparse_bytes(max(n_dof // dim, 1), dim)


LINEAR: dict[str, type[LinearSolver]] = {
    "auto": AutoLinear,
    "banded": Banded,
    "sparse": Sparse,
    "iterative": Iterative,
}


def linear_from(value: str | LinearSolver) -> LinearSolver:
    """A :class:`LinearSolver` from itself or its name."""
    if isinstance(value, LinearSolver):
        return value
    if isinstance(value, str) and value in LINEAR:
        return LINEAR[value]()
    raise ValueError(f"linear must be one of {sorted(LINEAR)} (or a rheojax LinearSolver), got {value!r}")


def build_layout(
    choice: LinearSolver,
    rows: np.ndarray,
    cols: np.ndarray,
    n_dof: int,
    dim: int,
    nodes: np.ndarray | None = None,
) -> tuple[Layout, str]:
    """The layout of the backend ``choice`` picks for the pattern, and why (``nodes``,
    the coordinates: needed by the iterative backend)."""
    band = banded_layout(rows, cols, n_dof, dim)
    name, why = choice.choose(band, dim)
    if name == "sparse":
        return sparse_layout(rows, cols, n_dof, dim), why
    if name == "iterative":
        if nodes is None:
            raise ValueError("the iterative backend needs the nodes' coordinates")
        it = choice if isinstance(choice, Iterative) else Iterative()
        return iterative_layout(rows, cols, n_dof, dim, nodes, it.rtol, it.maxiter), why
    return band, why
