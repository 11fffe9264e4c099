"""Host-side Krylov solves preconditioned by smoothed-aggregation algebraic multigrid
(pyamg), for the iterative linear-solver backend (:mod:`rheojax.fe._iterative`).

One :class:`AmgPool` serves one sparsity pattern (a scenario's). "Factorising" a matrix
builds its multigrid hierarchy (the setup: aggregation of strongly coupled nodes, the
smoothed prolongators, the coarse operators), whose storage is a small multiple of the
matrix itself, not the fill of a direct factor; a solve runs preconditioned conjugate
gradients (symmetric matrices) or GMRES (nonsymmetric ones: Coulomb friction's mixed
rows) to a relative residual ``rtol``. As in the direct backend's pool, a few
hierarchies are kept and found again by the matrix's exact values, so a matrix the
solver keeps (modified Newton, a resolvent) is set up once.

The near-nullspace the aggregation preserves is the rigid-body motions of the nodes
(three in 2D, six in 3D) with the constrained dofs removed: the modes that make
elasticity hard for plain aggregation. The pool counts its setups, solves and Krylov
iterations (:attr:`AmgPool.counts`).
"""

from __future__ import annotations

import threading
import warnings

import numpy as np
import scipy.sparse as sp

__all__ = ["AmgPool", "available", "require", "rigid_body_modes"]

# the largest coarsest level whose eigenvalues are checked densely (the hierarchy
# stops at ~300 unknowns; aggregation that stalls can leave more)
_COARSE_CHECK = 600

_MISSING = (
    "the iterative linear solver needs pyamg (algebraic multigrid): pip install -e '.[iterative]' "
    "(or choose linear = 'banded' or 'sparse')"
)


def available() -> bool:
    """Whether pyamg imports here."""
    try:
        import pyamg  # noqa: F401
    except Exception:
        return False
    return True


def require() -> None:
    """Raise ImportError with the install line where pyamg is missing."""
    if not available():
        raise ImportError(_MISSING)


def rigid_body_modes(nodes: np.ndarray) -> np.ndarray:
    """The rigid-body motions of the nodes (n, d) as columns over the n·d dofs:
    d translations and d(d-1)/2 rotations about the centroid, (n·d, 3) in 2D,
    (n·d, 6) in 3D."""
    x = np.asarray(nodes, np.float64)
    x = x - x.mean(axis=0)
    n, d = x.shape
    pairs = [(0, 1)] if d == 2 else [(0, 1), (1, 2), (2, 0)]
    modes = np.zeros((n, d, d + len(pairs)))
    for c in range(d):
        modes[:, c, c] = 1.0
    for k, (a, b) in enumerate(pairs):  # rotation in the (a, b) plane
        modes[:, a, d + k] = -x[:, b]
        modes[:, b, d + k] = x[:, a]
    return modes.reshape(n * d, -1)


class _Slot:
    """One multigrid hierarchy (of a matrix or its transpose) and its values."""

    def __init__(self, values: np.ndarray, matrix: sp.csr_matrix, ml, ok: bool):
        self.values = values
        self.matrix = matrix
        self.ml = ml
        self.ok = ok


class AmgPool:
    """Multigrid hierarchies of matrices on one sparse pattern, kept while they are
    asked for, and the Krylov solves with them.

    Args:
        rows, cols: the pattern (coordinate form; duplicates not allowed), length nnz.
        n: the matrix size; ``dim``: dofs per node (the block size of the aggregation).
        nodes: the nodes' coordinates (n / dim, dim), for the rigid-body modes.
        rtol: the relative residual ‖b - A x‖ / ‖b‖ a solve reaches.
        maxiter: the most Krylov iterations of one solve; one that does not reach
            ``rtol`` returns NaN.
        slots: how many hierarchies of each kind (symmetric / not) are kept.
    """

    def __init__(
        self,
        rows: np.ndarray,
        cols: np.ndarray,
        n: int,
        dim: int,
        nodes: np.ndarray,
        rtol: float,
        maxiter: int,
        slots: int = 4,
    ):
        rows, cols = np.asarray(rows), np.asarray(cols)
        self.n, self.dim, self.rtol, self.maxiter, self.n_slots = n, dim, rtol, maxiter, slots
        self._order = np.lexsort((cols, rows))  # CSR order of the pattern
        self._template = sp.csr_matrix((np.ones(len(rows)), (rows[self._order], cols[self._order])), shape=(n, n))
        self._template.sort_indices()
        self._modes = rigid_body_modes(nodes)
        self._slots: dict[tuple[bool, bool], list[_Slot]] = {}
        self._lock = threading.Lock()
        self.setups = 0
        self.solves = 0
        self.iterations = 0
        self.complexity = 0.0  # operator complexity of the last hierarchy

    @property
    def counts(self) -> dict[str, int]:
        """Setups, solves and Krylov iterations so far."""
        return {"setups": self.setups, "solves": self.solves, "iterations": self.iterations}

    @property
    def bytes_estimate(self) -> int:
        """Bytes the hierarchies may hold when every slot is filled: the operators of
        all levels (operator complexity ≤ 2) and the prolongators, per slot, twice
        (symmetric and nonsymmetric kinds)."""
        return int(len(self._order) * 12 * 2 * 2 * self.n_slots)

    def __getstate__(self):  # hierarchies do not travel: a copy starts empty
        state = self.__dict__.copy()
        state["_slots"] = {}
        state["_lock"] = None
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._lock = threading.Lock()

    def _setup(self, data: np.ndarray, symmetric: bool, transposed: bool) -> _Slot:
        import pyamg

        A = self._template.copy()
        A.data[:] = data
        if transposed:
            A = A.T.tocsr()
            A.sort_indices()
        diag = A.diagonal()
        ok = bool(np.all(np.isfinite(data)) and np.all(diag > 0))
        ml = None
        if ok:
            # the constrained dofs (identity rows of the masked matrix) leave the modes
            off = abs(A) - sp.diags(np.abs(diag))
            coupled = np.asarray(off.sum(axis=1)).ravel() > 0
            B = self._modes * coupled[:, None]
            try:
                ml = pyamg.smoothed_aggregation_solver(
                    A.tobsr(blocksize=(self.dim, self.dim)),
                    B=B,
                    symmetry="symmetric" if symmetric else "nonsymmetric",
                    max_coarse=300,
                    coarse_solver="splu",
                )
                self.complexity = float(ml.operator_complexity())
            except Exception:  # noqa: BLE001 - a singular coarse level, say
                ok = False
            if ok and symmetric:
                ok = self._no_negative_curvature(A, ml)
        self.setups += 1
        return _Slot(data, A, ml, ok)

    def _no_negative_curvature(self, A: sp.csr_matrix, ml) -> bool:
        """The iterative backend's test of positive definiteness (PARDISO's is the
        inertia). First the coarsest level's Galerkin operator PᵀAP, which is positive
        definite wherever A is and holds A's smooth modes (those a buckling mode is made
        of): a negative eigenvalue of it proves A indefinite. Then conjugate
        gradients with the hierarchy on a fixed random right-hand side, to a loose
        tolerance, must meet no direction p with pᵀAp ≤ 0 (they may converge before
        they find a negative mode, so this part alone decides by round-off). An
        indefinite tangent (a released, prestressed body) then fails its
        "factorisation", and the finite-strain Newton shifts it, as it does with the
        direct backends, instead of every solve with it breaking down (NaN) and the step
        never being taken."""
        import pyamg

        coarse = ml.levels[-1].A
        if coarse.shape[0] <= _COARSE_CHECK:
            Ac = coarse.toarray()
            # semidefinite where aggregates of constrained dofs leave P a zero column
            ev = np.linalg.eigvalsh(0.5 * (Ac + Ac.T))
            if ev[0] < -1e-10 * np.max(np.abs(ev)):
                return False
        b = np.random.default_rng(0).standard_normal(self.n)
        with warnings.catch_warnings(record=True):  # pyamg warns where it aborts
            _, info = pyamg.krylov.cg(A, b, tol=1e-6, maxiter=self.maxiter, M=ml.aspreconditioner(cycle="V"))
        return info >= 0  # < 0: CG met negative curvature

    def _slot(self, values: np.ndarray, symmetric: bool, transposed: bool) -> _Slot:
        """The slot holding the hierarchy of ``values`` (pattern order; its transpose
        where ``transposed`` and not symmetric), set up if none does."""
        transposed = transposed and not symmetric
        data = np.ascontiguousarray(np.asarray(values, np.float64)[self._order])
        slots = self._slots.setdefault((symmetric, transposed), [])
        for k, slot in enumerate(slots):
            if np.array_equal(slot.values, data):
                slots.append(slots.pop(k))
                return slot
        if len(slots) >= self.n_slots:
            slots.pop(0)
        slot = self._setup(data, symmetric, transposed)
        slots.append(slot)
        return slot

    def factor(self, values: np.ndarray, symmetric: bool) -> bool:
        """Set up (or find) the hierarchy of the matrix; True where that succeeded (the
        values finite, the diagonal positive, and, symmetric, no negative curvature
        found: :meth:`_no_negative_curvature`)."""
        with self._lock:
            return bool(self._slot(values, symmetric, False).ok)

    def solve(self, values: np.ndarray, rhs: np.ndarray, symmetric: bool, transposed: bool = False) -> np.ndarray:
        """x with ‖b - A x‖ ≤ rtol ‖b‖ (Aᵀ with ``transposed``) for each column b of
        rhs, (n,) or (n, k); NaN where the setup failed or the Krylov iteration did
        not reach rtol in ``maxiter`` iterations."""
        import pyamg

        b = np.asarray(rhs, dtype=np.float64)
        b2 = b.reshape(self.n, -1)
        out = np.full_like(b2, np.nan)
        with self._lock:
            slot = self._slot(values, symmetric, transposed)
            if slot.ok:
                M = slot.ml.aspreconditioner(cycle="V")
                krylov = pyamg.krylov.cg if symmetric else pyamg.krylov.gmres
                maxiter = self.maxiter if symmetric else min(self.maxiter, self.n)  # GMRES: at most n
                for j in range(b2.shape[1]):
                    col = b2[:, j]
                    if not np.any(col):
                        out[:, j] = 0.0
                        continue
                    res: list[float] = []
                    # recorded, not shown (pyamg's CG warns of an indefinite matrix, which
                    # is reported as NaN); the filters pyamg sets are restored after
                    with warnings.catch_warnings(record=True):
                        x, info = krylov(slot.matrix, col, tol=self.rtol, maxiter=maxiter, M=M, residuals=res)
                    self.solves += 1
                    self.iterations += max(len(res) - 1, 0)
                    if info == 0 and np.all(np.isfinite(x)):
                        out[:, j] = x
        return out.reshape(b.shape)
