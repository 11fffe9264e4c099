"""Banded (block-tridiagonal) Cholesky: exact solves, masks, gradients, vmap."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rheojax as rj
from rheojax.fe._assembly import assemble
from rheojax.fe._linalg import banded_layout
from rheojax.sim import lame_factors


@pytest.fixture(scope="module")
def setup():
    mesh = rj.mesh.semicircle(0.04, 6)
    asm = assemble(mesh)
    lay = banded_layout(asm.rows, asm.cols, asm.n_dof, 2)
    free = np.ones(asm.n_dof)
    free[np.r_[2 * mesh.node_set("bottom"), 2 * mesh.node_set("bottom") + 1]] = 0
    return mesh, asm, lay, free


def _dense_solve(A, rhs, free):
    f = free.astype(bool)
    x = np.zeros_like(rhs)
    x[f] = np.linalg.solve(A[np.ix_(f, f)], rhs[f])
    return x


def test_layout_is_block_tridiagonal_and_small(setup):
    mesh, asm, lay, _ = setup
    assert lay.nb * lay.b >= asm.n_dof
    assert lay.b % 2 == 0 and lay.b < asm.n_dof / 2  # RCM actually made it banded


def test_solve_matches_dense(setup):
    mesh, asm, lay, free = setup
    K = asm.stiffness(*lame_factors(0.35))
    fac = lay.factor(jnp.asarray(K), jnp.asarray(free))
    rhs = np.random.default_rng(0).normal(size=(asm.n_dof, 4))
    x = np.asarray(lay.solve(fac, jnp.asarray(rhs), jnp.asarray(free)))
    xd = _dense_solve(asm.dense(K), rhs, free)
    assert np.abs(x - xd).max() < 1e-9 * np.abs(xd).max()
    assert np.all(x[free == 0] == 0)


def test_gradient_and_vmap(setup):
    mesh, asm, lay, free = setup
    rhs = jnp.asarray(np.random.default_rng(1).normal(size=asm.n_dof))
    free_j = jnp.asarray(free)

    def g(nu):
        K = asm.stiffness(*lame_factors(nu))
        return jnp.sum(lay.solve(lay.factor(K, free_j), rhs, free_j) ** 2)

    nu, h = 0.31, 1e-6
    fd = (g(nu + h) - g(nu - h)) / (2 * h)
    assert np.isclose(jax.grad(g)(nu), fd, rtol=1e-6)
    nus = jnp.array([0.1, 0.25, 0.45])
    assert np.allclose(jax.vmap(g)(nus), np.array([g(v) for v in nus]), rtol=1e-12)


def test_repeated_pattern_entries_sum_and_single_block(setup):
    """A pattern with repeated entries sums them into the band; a matrix that fits one
    block is solved by the same code path (nb = 1)."""
    mesh, asm, lay, free = setup
    K = jnp.asarray(asm.stiffness(*lame_factors(0.3)))
    rows2, cols2 = np.r_[asm.rows, asm.rows], np.r_[asm.cols, asm.cols]  # every entry twice
    lay2 = banded_layout(rows2, cols2, asm.n_dof, 2)
    D, L = lay.band(K)
    D2, L2 = lay2.band(jnp.concatenate([0.25 * K, 0.75 * K]))
    assert np.allclose(D, D2, rtol=1e-14, atol=0) and np.allclose(L, L2, rtol=1e-14, atol=0)
    small = rj.mesh.rectangle(0.01, 0.01, 2, 2)
    asm_s = assemble(small)
    lay_s = banded_layout(asm_s.rows, asm_s.cols, asm_s.n_dof, 2, min_block=asm_s.n_dof)
    assert lay_s.nb == 1
    Ks = asm_s.stiffness(*lame_factors(0.3))
    free_s = np.ones(asm_s.n_dof)
    free_s[:4] = 0
    rhs = np.random.default_rng(2).normal(size=asm_s.n_dof)
    x = lay_s.solve(lay_s.factor(jnp.asarray(Ks), jnp.asarray(free_s)), jnp.asarray(rhs), jnp.asarray(free_s))
    xd = _dense_solve(asm_s.dense(Ks), rhs, free_s)
    assert np.abs(np.asarray(x) - xd).max() < 1e-10 * np.abs(xd).max()


def _mix(asm, mesh, free, seed=0):
    """The free mask and RowMix of Coulomb friction: a few nodes off the bottom have
    their y dof constrained (a normal contact) and x free (sliding); the x row gains c
    times the (constrained) y row of the same node."""
    from rheojax.fe._linalg import RowMix

    rng = np.random.default_rng(seed)
    nodes = rng.choice(np.setdiff1d(np.arange(mesh.n_nodes), mesh.node_set("bottom")), 5, replace=False)
    fr = free.copy()
    fr[2 * nodes + 1] = 0.0
    coef = np.zeros(asm.n_dof)
    src = np.arange(asm.n_dof)
    coef[2 * nodes] = rng.uniform(-0.8, 0.8, len(nodes))
    src[2 * nodes] = 2 * nodes + 1
    # on the rows of those nodes and a few unmixed ones (coef 0), as contact supplies it
    rows = np.concatenate([2 * nodes, 2 * nodes + 1, [0, 1]])
    return fr, RowMix(jnp.asarray(rows), jnp.asarray(coef[rows]), jnp.asarray(src[rows])), coef, src


def test_mixed_rows_solve_matches_dense(setup):
    """(E K)_ff x = rhs with E = I + c e_b e_aᵀ at some nodes (b free, a constrained:
    the unmasked row a enters the free row b) equals the dense solve, by the block LU on
    the band; E x is the dense product; a factor made once solves again."""
    mesh, asm, lay, free = setup
    K = asm.stiffness(*lame_factors(0.35))
    fr, mix, coef, src = _mix(asm, mesh, free)
    E = np.eye(asm.n_dof)
    E[np.arange(asm.n_dof), src] += coef
    rhs = np.random.default_rng(1).normal(size=(asm.n_dof, 3))
    assert np.abs(np.asarray(mix.apply(jnp.asarray(rhs))) - E @ rhs).max() <= 1e-14 * np.abs(rhs).max()
    x = np.asarray(lay.solve_values_mixed(jnp.asarray(K), mix, jnp.asarray(rhs), jnp.asarray(fr)))
    ref = _dense_solve(E @ asm.dense(K), rhs, fr)
    assert np.abs(ref).max() > 1.0  # a nonsingular system, a solution that is not zero
    assert np.abs(x - ref).max() <= 1e-10 * np.abs(ref).max()
    D, L = lay.band(jnp.asarray(K))
    fac = lay.factor_mixed(D, L, mix, jnp.asarray(fr))
    x2 = np.asarray(lay.solve(fac, jnp.asarray(rhs), jnp.asarray(fr)))
    assert np.abs(x2 - ref).max() <= 1e-10 * np.abs(ref).max()


def test_mixed_rows_solve_derivatives_match_differences(setup):
    """The implicit jvp of the mixed solve, through the stiffness values (Poisson's
    ratio) and the mixing coefficients, against central differences; reverse mode
    equals forward mode."""
    mesh, asm, lay, free = setup
    from rheojax.fe._linalg import RowMix

    fr, mix0, _, _ = _mix(asm, mesh, free, seed=2)
    rhs = jnp.asarray(np.random.default_rng(3).normal(size=asm.n_dof))

    def f(p):
        K = asm.stiffness(*lame_factors(p[0]))
        mix = RowMix(mix0.dofs, mix0.coef * p[1], mix0.src)
        return lay.solve_values_mixed(K, mix, mix.apply(asm.matvec(K, rhs)), jnp.asarray(fr))

    p0 = jnp.array([0.3, 1.0])
    J = np.asarray(jax.jacfwd(f)(p0))
    h = 1e-6
    for k in range(2):
        e = jnp.zeros(2).at[k].set(h)
        fd = (np.asarray(f(p0 + e)) - np.asarray(f(p0 - e))) / (2 * h)
        assert np.abs(fd).max() > 1e-3 * np.abs(np.asarray(f(p0))).max()  # a derivative that is not zero
        assert np.abs(J[:, k] - fd).max() <= 1e-6 * np.abs(fd).max()
    Jr = np.asarray(jax.jacrev(f)(p0))
    assert np.abs(Jr - J).max() <= 1e-10 * np.abs(J).max()
