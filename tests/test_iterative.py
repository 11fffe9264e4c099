"""The iterative linear-solver backend (conjugate gradients / GMRES with algebraic
multigrid): its solves against the banded ones and their residuals against the Krylov
tolerance, NaN where it cannot converge, gradients against finite differences and the
banded ones, vmap against a loop, the rigid-body modes, the choice "auto" makes, and
simulations against the banded and sparse backends."""

import pickle
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import rel_err

import rheojax as rj
from rheojax.fe import _pardiso
from rheojax.fe._amg import rigid_body_modes
from rheojax.fe._assembly import assemble
from rheojax.fe._iterative import IterativeLayout, iterative_layout
from rheojax.fe._linalg import NodeCoupling, RowMix, banded_layout
from rheojax.fe._linear import build_layout
from rheojax.io import load_scenario


def _problem(mesh, rtol=1e-10, maxiter=1000):
    """A stiffness plus a little mass, the bottom face fixed, a random load; meshes of
    more than 300 dofs, so that the multigrid has several levels."""
    asm = assemble(mesh, 0.03, 1000.0)
    K = asm.stiffness(*rj.lame_factors(0.3)) * 1e5 + 1e2 * jnp.asarray(asm.mass_consistent)
    n, d = asm.n_dof, mesh.dim
    bottom = np.flatnonzero(mesh.nodes[:, -1] < 1e-12)
    free = np.ones(n)
    free[(bottom[:, None] * d + np.arange(d)).ravel()] = 0.0
    rhs = jnp.asarray(np.random.default_rng(0).normal(size=n))
    band = banded_layout(asm.rows, asm.cols, n, d)
    it = iterative_layout(asm.rows, asm.cols, n, d, mesh.nodes, rtol, maxiter)
    return asm, K, jnp.asarray(free), rhs, band, it


def _mesh(dim):
    return rj.mesh.rectangle(0.03, 0.015, 30, 15) if dim == 2 else rj.mesh.box(0.02, 0.02, 0.01, 8, 8, 4)


@pytest.fixture(scope="module", params=[2, 3], ids=["2d", "3d"])
def problem(request):
    return _problem(_mesh(request.param))


def _free_residual(asm, values, x, rhs, free):
    A = asm.dense(values)
    f = np.flatnonzero(np.asarray(free))
    return np.linalg.norm(A[np.ix_(f, f)] @ np.asarray(x)[f] - np.asarray(rhs)[f]) / np.linalg.norm(np.asarray(rhs)[f])


def test_solves_equal_the_banded_ones(problem):
    """Symmetric (CG), row-mixed (Coulomb friction: GMRES) and coupled, shifted
    matrices: the solution equals the banded one to 1e-8 of its size, the constrained
    dofs are 0, the multigrid had more than one level and the Krylov iterations ran."""
    asm, K, free, rhs, band, it = problem
    d = asm.dim
    before = it.pool.counts
    x_b, x_i = band.solve_values(K, rhs, free), it.solve_values(K, rhs, free)
    assert rel_err(x_i, x_b) <= 1e-8
    assert float(jnp.max(jnp.abs(x_i * (1 - free)))) == 0.0
    assert it.pool.complexity > 1.0 and it.pool.counts["iterations"] - before["iterations"] > 3

    k = np.flatnonzero(np.asarray(free)[::d])[[3, 7]]  # two free nodes
    mix = RowMix(jnp.asarray(d * k + 1), jnp.array([0.3, -0.2]), jnp.asarray(d * k))
    assert rel_err(it.solve_values_mixed(K, mix, rhs, free), band.solve_values_mixed(K, mix, rhs, free)) <= 1e-8
    fb = band.factor_matrix_mixed(band.matrix(K), mix, free)
    fi = it.factor_matrix_mixed(it.matrix(K), mix, free)
    assert rel_err(it.solve(fi, rhs, free), band.solve(fb, rhs, free)) <= 1e-8

    n7 = int(k[0])
    C = NodeCoupling(
        jnp.array([n7 * d, n7 * d + 1]), jnp.array([1e3, 2e3]), jnp.array([3e2, 3e2]), jnp.array([n7 * d + 1, n7 * d])
    )
    Mb = band.shifted(band.with_coupling(band.matrix(K), C, 0.5), 2.0)
    Mi = it.shifted(it.with_coupling(it.matrix(K), C, 0.5), 2.0)
    assert rel_err(it.matvec(Mi, rhs), band.matvec(Mb, rhs)) <= 1e-13
    fac_b, fac_i = band.factor_matrix(Mb, free), it.factor_matrix(Mi, free)
    assert bool(it.factor_ok(fac_i))
    assert rel_err(it.solve(fac_i, rhs, free), band.solve(fac_b, rhs, free)) <= 1e-8


@pytest.mark.parametrize("rtol", [1e-4, 1e-8, 1e-11])
def test_a_solve_reaches_its_relative_residual(rtol):
    """‖b - A x‖ ≤ rtol ‖b‖ on the free equations at every tolerance, and a looser one
    takes fewer iterations than a tighter one."""
    asm, K, free, rhs, _, it = _problem(_mesh(3), rtol=rtol)
    x = it.solve_values(K, rhs, free)
    assert _free_residual(asm, K, x, rhs * free, free) <= rtol
    _, _, _, _, _, tight = _problem(_mesh(3), rtol=rtol * 1e-2)
    tight.solve_values(K, rhs, free)
    assert it.pool.counts["iterations"] < tight.pool.counts["iterations"]


def test_a_solve_that_does_not_converge_is_nan_not_a_wrong_number():
    """Too few Krylov iterations allowed, or an indefinite matrix (K - σI beyond K's
    smallest eigenvalue): NaN on the free dofs."""
    asm, K, free, rhs, _, it = _problem(_mesh(2), maxiter=2)
    f = np.flatnonzero(np.asarray(free))
    assert np.all(np.isnan(np.asarray(it.solve_values(K, rhs, free))[f]))
    asm, K, free, rhs, _, it = _problem(_mesh(2))
    lo = np.linalg.eigvalsh(asm.dense(K)[np.ix_(f, f)])[0]
    bad = it.factor_matrix(it.shifted(it.matrix(K), -1.5 * lo), free)
    assert not bool(it.factor_ok(bad))  # the negative curvature is found at the set-up
    assert np.all(np.isnan(np.asarray(it.solve(bad, rhs, free))[f]))
    assert bool(it.factor_ok(it.factor_matrix(it.shifted(it.matrix(K), -0.5 * lo), free)))
    assert not bool(it.factor_ok(it.factor_matrix(it.matrix(K * jnp.nan), free)))


def test_gradients_through_the_iterative_solve_equal_finite_differences_and_the_banded_ones(problem):
    """d/da of a loss of x(a) = (a K + (1-a) M)⁻¹ (a b) and of the row-mixed solve,
    forward and reverse mode: equal to the banded backend's (1e-7) and to a fourth-order
    central difference of the exact (banded) solves (1e-6; differences of the iterative
    solves would amplify their 1e-10 residuals by 1/h)."""
    asm, K, free, rhs, band, it = problem
    d = asm.dim
    k = int(np.flatnonzero(np.asarray(free)[::d])[5])
    mix = RowMix(jnp.asarray([d * k + 1]), jnp.array([0.25]), jnp.asarray([d * k]))

    def loss(lay, a):
        x = lay.solve_values(a * K + (1 - a) * 1e2 * jnp.asarray(asm.mass_consistent), rhs * a, free)
        y = lay.solve_values_mixed(a * K, mix, rhs, free)
        return jnp.sum(x**2) * 1e8 + jnp.sum(jnp.sin(1e4 * y))

    a0 = 1.3
    g_rev = float(jax.grad(lambda a: loss(it, a))(a0))
    g_fwd = float(jax.jvp(lambda a: loss(it, a), (a0,), (1.0,))[1])
    g_band = float(jax.grad(lambda a: loss(band, a))(a0))
    h = 1e-4

    def f(a):
        return float(loss(band, a))

    fd = (-f(a0 + 2 * h) + 8 * f(a0 + h) - 8 * f(a0 - h) + f(a0 - 2 * h)) / (12 * h)
    assert g_rev == pytest.approx(g_band, rel=1e-7)
    assert g_fwd == pytest.approx(g_band, rel=1e-7)
    assert g_rev == pytest.approx(fd, rel=1e-6)


def test_vmap_of_the_iterative_solve_equals_a_loop(problem):
    asm, K, free, rhs, band, it = problem
    scales = jnp.array([0.5, 1.0, 3.0])
    batched = jax.jit(jax.vmap(lambda s: it.solve_values(s * K, rhs, free)))(scales)
    for k, s in enumerate(scales):
        assert rel_err(batched[k], it.solve_values(s * K, rhs, free)) <= 1e-14


def test_a_hierarchy_is_reused_while_its_matrix_is_asked_for():
    """Solving again with the same matrix sets up no new multigrid hierarchy; a new
    matrix does; a pickled layout (another process) starts without them."""
    asm, K, free, rhs, _, it = _problem(_mesh(2))
    fac = it.factor_matrix(it.matrix(K), free)
    it.solve(fac, rhs, free)
    before = it.pool.setups
    for _ in range(3):
        it.solve(fac, 2 * rhs, free)
    assert it.pool.setups == before
    it.solve_values(2 * K, rhs, free)
    assert it.pool.setups == before + 1
    copy = pickle.loads(pickle.dumps(it))
    assert copy.pool.setups == before + 1 and not copy.pool._slots  # noqa: SLF001
    assert rel_err(copy.solve(fac, rhs, free), it.solve(fac, rhs, free)) <= 1e-8


@pytest.mark.parametrize("dim", [2, 3])
def test_the_rigid_body_modes_are_the_stiffness_null_space(dim):
    """K B = 0 for the unconstrained stiffness (to rounding), and B has full rank
    (3 modes in 2D, 6 in 3D)."""
    mesh = rj.mesh.rectangle(0.03, 0.015, 6, 3) if dim == 2 else rj.mesh.box(0.02, 0.02, 0.01, 3, 3, 2)
    asm = assemble(mesh)
    A = asm.dense(asm.stiffness(*rj.lame_factors(0.3)))
    B = rigid_body_modes(mesh.nodes)
    assert B.shape == (asm.n_dof, 3 if dim == 2 else 6)
    assert np.linalg.matrix_rank(B) == B.shape[1]
    assert np.max(np.abs(A @ B)) <= 1e-10 * np.max(np.abs(A)) * np.max(np.abs(B))


def test_auto_takes_the_iterative_backend_where_a_direct_factor_does_not_fit(monkeypatch):
    mesh = rj.mesh.rectangle(0.03, 0.015, 6, 3)
    asm = assemble(mesh)
    args = (asm.rows, asm.cols, asm.n_dof, 2, mesh.nodes)
    lay, why = build_layout(rj.AutoLinear(max_band_work=1.0, max_direct_bytes=1.0), *args)
    assert lay.name == "iterative" and "direct factor" in why and "> 1e-09 GB" in why
    lay, why = build_layout(rj.AutoLinear(max_band_work=1.0, max_direct_bytes=1e12), *args)
    assert lay.name == "sparse" and "<=" in why
    monkeypatch.setattr(_pardiso, "available", lambda: False)  # no direct backend here
    lay, why = build_layout(rj.AutoLinear(max_band_work=1.0, max_direct_bytes=1e12), *args)
    assert lay.name == "iterative" and "pypardiso is not installed" in why
    monkeypatch.undo()
    lay, why = build_layout(rj.Iterative(rtol=1e-6), *args)
    assert lay.name == "iterative" and lay.pool.rtol == 1e-6  # pyright: ignore[reportAttributeAccessIssue]
    with pytest.raises(ValueError, match="rtol"):
        rj.Iterative(rtol=2.0)
    with pytest.raises(ValueError, match="coordinates"):
        build_layout(rj.Iterative(), *args[:4])


@pytest.mark.parametrize(
    "mode, kinematics",
    [
        pytest.param(rj.QuasiStatic(), "small", id="qs-small"),
        pytest.param(rj.QuasiStatic(), "finite", id="qs-finite"),
        pytest.param(rj.Dynamic(mass="consistent"), "small", id="dyn-consistent", marks=pytest.mark.extended),
    ],
)
def test_simulations_equal_the_banded_ones(mode, kinematics):
    """Push, hold, release with the κ switch on a mesh of 861 nodes (a multigrid of two
    levels): force and displacements of the iterative backend equal the banded one's
    (1e-8 of the peak), with the same step counts; Result.stats counts the Krylov work
    the pool did."""
    mesh = rj.mesh.rectangle(0.03, 0.015, 40, 20)
    prot = rj.push_hold_release(1e-3, 1.2, 2.0, 8.0)
    body = rj.Body(thickness=0.03, density=1000.0, kinematics=kinematics)
    sc = rj.flat_compression(mesh, prot, body=body, mode=mode, ts=np.linspace(0, 8, 17))
    mat = rj.Material.preset("clay")
    b = rj.simulate(mat, sc)
    it_sc = sc.replace(linear="iterative")
    layout = it_sc.discretisation.layout
    assert isinstance(layout, IterativeLayout)
    pool = layout.pool
    before = pool.counts
    i = rj.simulate(mat, it_sc)
    assert b.stats["linear"] == "banded" and i.stats["linear"] == "iterative"
    assert rel_err(i.force, b.force) <= 1e-8
    assert rel_err(i.u, b.u) <= 1e-8
    assert int(i.num_steps) == int(b.num_steps)
    stats = i.stats
    assert stats["krylov_iterations"] == pool.counts["iterations"] - before["iterations"] > stats["krylov_solves"] > 0
    assert stats["multigrid_setups"] >= 1
    assert jax.jit(lambda m: rj.simulate(m, it_sc))(mat).krylov is None  # not counted under jit


@pytest.mark.extended  # ~1.5 min: a reverse-mode gradient compiled for two backends
def test_gradient_of_a_simulation_through_the_iterative_backend():
    """d(Σ force²)/dE₁ of a quasi-static push, hold and release, reverse mode through the
    Krylov solves: equal to the banded backend's (1e-7) and to a central difference (1e-6)."""
    mesh = rj.mesh.rectangle(0.03, 0.015, 40, 20)
    prot = rj.push_hold_release(1e-3, 1.0, 1.0, 4.0)
    sc = rj.flat_compression(mesh, prot, body=rj.Body(thickness=0.03), ts=9, rtol=1e-9)
    base = rj.Material.preset("clay")

    def loss(scenario, e1):
        m = rj.Material(base.poisson, jnp.stack([e1, base.E[1]]), base.c, base.alpha)
        return jnp.sum(rj.simulate(m, scenario).force ** 2)

    e = float(base.E[0])
    it = sc.replace(linear="iterative")
    g = {lin: float(jax.jit(jax.grad(lambda x, s=s: loss(s, x)))(e)) for lin, s in (("banded", sc), ("iterative", it))}
    h = 1e-4 * e
    fd = float((loss(it, e + h) - loss(it, e - h)) / (2 * h))
    assert g["iterative"] == pytest.approx(g["banded"], rel=1e-7)
    assert g["iterative"] == pytest.approx(fd, rel=1e-6) and abs(fd) > 0


@pytest.mark.extended  # ~1 min: contact with Coulomb friction (GMRES) and a 3D box
@pytest.mark.parametrize("example", ["block_push_coulomb.toml", "box_clay_3d.toml"])
def test_examples_equal_the_banded_ones(example):
    loaded = load_scenario(Path(__file__).parents[1] / "examples" / example)
    sc, mat = loaded.scenario, loaded.material
    assert mat is not None
    b = rj.simulate(mat, sc.replace(linear="banded"))
    i = rj.simulate(mat, sc.replace(linear="iterative"))
    assert rel_err(i.force, b.force) <= 1e-8
    assert rel_err(i.u, b.u) <= 1e-8


@pytest.mark.extended  # ~2 min: 3D at ~20k nodes, where the band no longer serves
def test_a_3d_box_of_20k_nodes_equals_the_sparse_direct_backend():
    """Quasi-static push, hold and release of a 3D box of 20,172 nodes (60,516 dofs):
    the iterative backend's force and displacements equal the sparse direct one's
    (1e-8 of the peak), and its memory estimate is below the direct one's."""
    mesh = rj.mesh.box(0.04, 0.04, 0.02, 40, 40, 11)
    prot = rj.push_hold_release(1e-3, 1.0, 1.0, 4.0)
    sc = rj.flat_compression(mesh, prot, body=rj.Body(), ts=5, linear="sparse")
    mat = rj.Material.preset("clay")
    s = rj.simulate(mat, sc)
    it = sc.replace(linear="iterative")
    i = rj.simulate(mat, it)
    assert mesh.n_nodes == 20172
    assert rel_err(i.force, s.force) <= 1e-8
    assert rel_err(i.u, s.u) <= 1e-8
    assert it.memory_estimate()["bands"] < sc.memory_estimate()["bands"]


def test_scenario_files_choose_the_iterative_backend(tmp_path):
    text = (Path(__file__).parents[1] / "examples" / "clay_flat.toml").read_text()
    path = tmp_path / "s.toml"
    path.write_text(text.replace("[solver]", '[solver]\nlinear = "iterative"'))
    sc = load_scenario(path).scenario
    assert sc.discretisation.layout.name == "iterative" and sc.options.linear == rj.Iterative()
