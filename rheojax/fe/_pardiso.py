"""Host-side sparse direct factorisations with Intel MKL PARDISO (through pypardiso).

One :class:`PardisoPool` serves one sparsity pattern (a scenario's). It holds a few
factorisations ("slots"), each a PARDISO handle with the pattern's analysis (the
fill-reducing METIS ordering and the symbolic factorisation, done once per slot) and
the numeric factorisation of the matrix it saw last. A request for a matrix a slot
holds (its values compared exactly) reuses that factorisation; otherwise the least
recently used slot refactorises numerically. So a factorisation kept by the caller
across the iterations of a solve costs one factorisation, as in the banded backend,
although only the matrix values cross from JAX.

Symmetric matrices are factorised as real symmetric indefinite (mtype -2: Bunch-Kaufman
pivoting on the upper triangle), which also reports the inertia: a factorisation is
"positive definite" when it has no negative and no perturbed pivot. Nonsymmetric ones
(Coulomb friction's mixed rows) as real nonsymmetric (mtype 11, with scaling and
matching). Transposed solves use PARDISO's own (iparm 12).

pypardiso's public ``factorize``/``solve`` redo the analysis at every call; the
phases are therefore called one by one (``set_phase`` and the call behind ``solve``).
"""

from __future__ import annotations

import threading

import numpy as np
import scipy.sparse as sp

__all__ = ["PardisoPool", "available", "require"]

_MISSING = (
    "the sparse linear solver needs pypardiso (Intel MKL PARDISO): pip install -e '.[sparse]' "
    "(or choose linear = 'banded')"
)


def available() -> bool:
    """Whether pypardiso and its MKL library load here."""
    try:
        import pypardiso

        pypardiso.PyPardisoSolver()
    except Exception:
        return False
    return True


def require() -> None:
    """Raise ImportError with the install line where pypardiso is missing."""
    if not available():
        raise ImportError(_MISSING)


def _iparm(solver, symmetric: bool) -> None:
    solver.set_iparm(1, 1)  # the values below, not PARDISO's defaults
    solver.set_iparm(2, 2)  # METIS nested dissection
    # symmetric: no iterative refinement unless pivots were perturbed (then PARDISO
    # takes two steps itself) -- Bunch-Kaufman without perturbation solves to round-off
    # already, and a step costs another solve and a product with the matrix; LU with
    # static pivoting (nonsymmetric): two steps, which its perturbed pivots need
    solver.set_iparm(8, 0 if symmetric else 2)
    solver.set_iparm(10, 8 if symmetric else 13)  # pivot perturbation 1e-8 / 1e-13
    solver.set_iparm(11, 0 if symmetric else 1)  # scaling (nonsymmetric)
    solver.set_iparm(13, 0 if symmetric else 1)  # weighted matching (nonsymmetric)
    solver.set_iparm(21, 1)  # Bunch-Kaufman pivoting (symmetric indefinite)


class _Slot:
    """One PARDISO handle: the analysis of a pattern and one numeric factorisation."""

    def __init__(self, matrix: sp.csr_matrix, symmetric: bool):
        import pypardiso

        self.solver = pypardiso.PyPardisoSolver(mtype=-2 if symmetric else 11)
        _iparm(self.solver, symmetric)
        self.solver.set_iparm(18, -1)  # report the nonzeros of the factors
        self.matrix: sp.csr_matrix = matrix.copy()  # type: ignore[assignment]
        self.values: np.ndarray | None = None
        self.ok = False
        self.n = len(matrix.indptr) - 1
        self._phase(11, np.zeros((self.n, 1)))
        self.factor_nnz = int(self.solver.get_iparm(18))

    def _phase(self, phase: int, b: np.ndarray, transposed: bool = False) -> np.ndarray:
        self.solver.set_iparm(12, 2 if transposed else 0)
        self.solver.set_phase(phase)
        return self.solver._call_pardiso(self.matrix, np.asfortranarray(b))

    def factor(self, values: np.ndarray) -> bool:
        import pypardiso

        self.matrix.data[:] = values
        self.values = values.copy()
        try:
            self._phase(22, np.zeros((self.n, 1)))
        except pypardiso.pardiso_wrapper.PyPardisoError:
            self.ok = False
        else:
            sym = self.solver.mtype == -2
            # positive definite: no negative eigenvalue, no perturbed pivot
            self.ok = bool(self.solver.get_iparm(23) == 0 and self.solver.get_iparm(14) == 0) if sym else True
        return self.ok

    def solve(self, b: np.ndarray, transposed: bool) -> np.ndarray:
        if not self.ok:
            return np.full_like(b, np.nan)
        x = self._phase(33, b, transposed=transposed and self.solver.mtype != -2)
        return x.reshape(b.shape)


class PardisoPool:
    """Factorisations of matrices on one sparse pattern, kept while they are asked for.

    Args:
        rows, cols: the pattern (coordinate form; duplicates not allowed), length nnz.
        n: the matrix size.
        slots: how many factorisations of each kind (symmetric / not) are kept.
    """

    def __init__(self, rows: np.ndarray, cols: np.ndarray, n: int, slots: int = 4):
        rows, cols = np.asarray(rows), np.asarray(cols)
        self.n, self.n_slots = n, slots
        order = np.lexsort((cols, rows))  # CSR order of the whole pattern
        self._full = order
        upper = order[rows[order] <= cols[order]]  # CSR order of its upper triangle
        self._upper = upper
        self._templates = {
            False: sp.csr_matrix((np.ones(len(order)), (rows[order], cols[order])), shape=(n, n)),
            True: sp.csr_matrix((np.ones(len(upper)), (rows[upper], cols[upper])), shape=(n, n)),
        }
        for m in self._templates.values():
            m.sort_indices()
        self._slots: dict[bool, list[_Slot]] = {False: [], True: []}
        self._lock = threading.Lock()
        self.factorisations = 0
        first = _Slot(self._templates[True], True)  # analyses the pattern once, kept
        self._slots[True].append(first)
        self.factor_nnz = first.factor_nnz

    @property
    def bytes_estimate(self) -> int:
        """Bytes of the factorisations when every slot is filled (LU: twice the
        symmetric factor's nonzeros)."""
        return int(self.factor_nnz * 8 * 3 * self.n_slots * 1.2)

    def __getstate__(self):  # PARDISO handles do not travel: a copy starts empty
        state = self.__dict__.copy()
        state["_slots"] = {False: [], True: []}
        state["_lock"] = None
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._lock = threading.Lock()

    def _slot(self, values: np.ndarray, symmetric: bool) -> _Slot:
        """The slot holding the factorisation of ``values`` (pattern order), made if
        none does; the slot becomes the most recently used."""
        data = np.ascontiguousarray(values[self._upper if symmetric else self._full], dtype=np.float64)
        slots = self._slots[symmetric]
        for k, slot in enumerate(slots):
            if slot.values is not None and np.array_equal(slot.values, data):
                slots.append(slots.pop(k))
                return slot
        empty = [k for k, slot in enumerate(slots) if slot.values is None]
        if empty:
            slot = slots.pop(empty[0])
        elif len(slots) < self.n_slots:
            slot = _Slot(self._templates[symmetric], symmetric)
        else:
            slot = slots.pop(0)
        slot.factor(data)
        self.factorisations += 1
        slots.append(slot)
        return slot

    def factor(self, values: np.ndarray, symmetric: bool) -> bool:
        """Factorise (or find) the matrix; True where it succeeded and, if symmetric,
        is positive definite."""
        with self._lock:
            return bool(self._slot(values, symmetric).ok)

    def solve(self, values: np.ndarray, rhs: np.ndarray, symmetric: bool, transposed: bool = False) -> np.ndarray:
        """x = A⁻¹ rhs (Aᵀ with ``transposed``); rhs (n,) or (n, k). NaN where the
        factorisation failed (or, symmetric, was not positive definite)."""
        b = np.asarray(rhs, dtype=np.float64)
        b2 = b.reshape(self.n, -1)
        with self._lock:
            x = self._slot(values, symmetric).solve(b2, transposed)
        return x.reshape(b.shape)
