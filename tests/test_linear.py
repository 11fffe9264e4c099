"""The linear-solver backends: the sparse direct one (PARDISO) against the banded one on
the same matrices and the same simulations, its gradients against finite differences
and the banded ones, vmap against a loop, and the choice "auto" makes."""

import pickle
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import rel_err

import rheojax as rj
from rheojax.fe._assembly import assemble
from rheojax.fe._linalg import NodeCoupling, RowMix, banded_layout
from rheojax.fe._linear import build_layout
from rheojax.fe._sparse import sparse_layout
from rheojax.io import load_scenario


def _pair(mesh):
    asm = assemble(mesh, 0.03, 1000.0)
    K = asm.stiffness(*rj.lame_factors(0.3)) * 1e5 + 1e2 * jnp.asarray(asm.mass_consistent)
    n, d = asm.n_dof, mesh.dim
    free = np.ones(n)
    free[np.r_[0:d, 3 * d : 4 * d + 1]] = 0.0
    rhs = jnp.asarray(np.random.default_rng(0).normal(size=n))
    return (
        asm,
        K,
        jnp.asarray(free),
        rhs,
        banded_layout(asm.rows, asm.cols, n, d),
        sparse_layout(asm.rows, asm.cols, n, d),
    )


@pytest.fixture(scope="module", params=[2, 3], ids=["2d", "3d"])
def pair(request):
    mesh = rj.mesh.rectangle(0.03, 0.015, 8, 4) if request.param == 2 else rj.mesh.box(0.02, 0.02, 0.01, 3, 3, 2)
    return _pair(mesh)


def test_solves_equal_the_banded_ones(pair):
    """Symmetric, row-mixed (Coulomb friction) and coupled (3D friction damper)
    matrices: the solution of the free block to 1e-11 of its size, constrained dofs 0,
    and the residual of the free equations at rounding level."""
    asm, K, free, rhs, band, sparse = pair
    d = asm.dim
    x_b, x_s = band.solve_values(K, rhs, free), sparse.solve_values(K, rhs, free)
    assert rel_err(x_s, x_b) <= 1e-11
    assert float(jnp.max(jnp.abs(x_s * (1 - free)))) == 0.0
    A = asm.dense(K)
    f = np.flatnonzero(np.asarray(free))
    res = A[np.ix_(f, f)] @ np.asarray(x_s)[f] - np.asarray(rhs)[f]
    assert np.max(np.abs(res)) <= 1e-9 * np.max(np.abs(rhs))

    # a row mix: dof d·k + 1 gains c times its node's dof d·k (a node of the free block)
    k = np.array([5, 9])
    mix = RowMix(jnp.asarray(d * k + 1), jnp.array([0.3, -0.2]), jnp.asarray(d * k))
    assert rel_err(sparse.solve_values_mixed(K, mix, rhs, free), band.solve_values_mixed(K, mix, rhs, free)) <= 1e-11
    fb = band.factor_matrix_mixed(band.matrix(K), mix, free)
    fs = sparse.factor_matrix_mixed(sparse.matrix(K), mix, free)
    assert rel_err(sparse.solve(fs, rhs, free), band.solve(fb, rhs, free)) <= 1e-11

    # a node coupling on two dofs of node 7, and a shift: M + 0.5 C + 2 I
    C = NodeCoupling(
        jnp.array([7 * d, 7 * d + 1]), jnp.array([1e3, 2e3]), jnp.array([3e2, 3e2]), jnp.array([7 * d + 1, 7 * d])
    )
    Mb = band.shifted(band.with_coupling(band.matrix(K), C, 0.5), 2.0)
    Ms = sparse.shifted(sparse.with_coupling(sparse.matrix(K), C, 0.5), 2.0)
    assert rel_err(sparse.matvec(Ms, rhs), band.matvec(Mb, rhs)) <= 1e-13
    fac_b, fac_s = band.factor_matrix(Mb, free), sparse.factor_matrix(Ms, free)
    assert bool(sparse.factor_ok(fac_s)) and bool(band.factor_ok(fac_b))
    assert rel_err(sparse.solve(fac_s, rhs, free), band.solve(fac_b, rhs, free)) <= 1e-11
    assert float(sparse.mean_free_diagonal(Ms, free)) == pytest.approx(
        float(band.mean_free_diagonal(Mb, free)), rel=1e-13
    )


def test_an_indefinite_matrix_is_reported_as_not_factorised(pair):
    """K - σI with σ beyond K's smallest eigenvalue: both backends say the positive
    definite factorisation failed, and the sparse solve gives NaN, not a wrong number."""
    asm, K, free, rhs, band, sparse = pair
    f = np.flatnonzero(np.asarray(free))
    lo = np.linalg.eigvalsh(asm.dense(K)[np.ix_(f, f)])[0]
    bad_b = band.factor_matrix(band.shifted(band.matrix(K), -2 * lo), free)
    bad_s = sparse.factor_matrix(sparse.shifted(sparse.matrix(K), -2 * lo), free)
    assert not bool(band.factor_ok(bad_b)) and not bool(sparse.factor_ok(bad_s))
    assert np.all(np.isnan(np.asarray(sparse.solve(bad_s, rhs, free))[f]))
    good = sparse.factor_matrix(sparse.shifted(sparse.matrix(K), -0.5 * lo), free)
    assert bool(sparse.factor_ok(good))


def test_gradients_through_the_sparse_solve_equal_finite_differences_and_the_banded_ones(pair):
    """d/da of a loss of x(a) = (a K)⁻¹ b and of the row-mixed solve, forward and reverse
    mode: equal to the banded backend's to 1e-10 and to central differences to 1e-6."""
    asm, K, free, rhs, band, sparse = pair
    d = asm.dim
    mix = RowMix(jnp.asarray([d * 5 + 1]), jnp.array([0.25]), jnp.asarray([d * 5]))

    def loss(lay, a):
        x = lay.solve_values(a * K + (1 - a) * 1e2 * jnp.asarray(asm.mass_consistent), rhs * a, free)
        y = lay.solve_values_mixed(a * K, mix, rhs, free)
        return jnp.sum(x**2) * 1e8 + jnp.sum(jnp.sin(1e4 * y))

    a0 = 1.3
    g_rev = float(jax.grad(lambda a: loss(sparse, a))(a0))
    g_fwd = float(jax.jvp(lambda a: loss(sparse, a), (a0,), (1.0,))[1])
    g_band = float(jax.grad(lambda a: loss(band, a))(a0))
    h = 1e-4  # the loss is ~2e4 with a slope ~50: smaller steps lose digits to cancellation
    fd = (float(loss(sparse, a0 + h)) - float(loss(sparse, a0 - h))) / (2 * h)
    assert g_rev == pytest.approx(g_band, rel=1e-10)
    assert g_fwd == pytest.approx(g_band, rel=1e-10)
    assert g_rev == pytest.approx(fd, rel=1e-6)


def test_vmap_of_the_sparse_solve_equals_a_loop(pair):
    asm, K, free, rhs, band, sparse = pair
    scales = jnp.array([0.5, 1.0, 3.0])
    batched = jax.jit(jax.vmap(lambda s: sparse.solve_values(s * K, rhs, free)))(scales)
    for k, s in enumerate(scales):
        assert rel_err(batched[k], sparse.solve_values(s * K, rhs, free)) <= 1e-14


def test_a_factorisation_is_reused_while_its_matrix_is_asked_for():
    """The host pool keeps recent factorisations: solving again with the same matrix
    (a kept factor across Newton iterations) refactorises nothing; a new matrix does."""
    asm, K, free, rhs, _, sparse = _pair(rj.mesh.rectangle(0.03, 0.015, 6, 3))
    fac = sparse.factor_matrix(sparse.matrix(K), free)
    sparse.solve(fac, rhs, free)
    before = sparse.pool.factorisations
    for _ in range(3):
        sparse.solve(fac, 2 * rhs, free)
    assert sparse.pool.factorisations == before
    sparse.solve_values(2 * K, rhs, free)
    assert sparse.pool.factorisations == before + 1
    copy = pickle.loads(pickle.dumps(sparse))  # a copy (another process) starts without them
    assert rel_err(copy.solve(fac, rhs, free), sparse.solve(fac, rhs, free)) <= 1e-14


def test_auto_keeps_the_band_for_small_meshes_and_says_why():
    mesh = rj.mesh.rectangle(0.03, 0.015, 6, 3)
    asm = assemble(mesh)
    lay, why = build_layout(rj.AutoLinear(), asm.rows, asm.cols, asm.n_dof, 2)
    assert lay.name == "banded" and why.startswith("auto: band")
    lay, why = build_layout(rj.AutoLinear(max_band_work=1.0), asm.rows, asm.cols, asm.n_dof, 2)
    assert lay.name == "sparse" and "> 1e+00" in why
    with pytest.raises(ValueError, match="linear must be one of"):
        rj.Scenario.build(mesh, [rj.fixed("bottom", mesh.node_set("bottom"))], 1.0, linear="cholmod")


def _simulations(sc, mat):
    out = {}
    for linear in ("banded", "sparse"):
        res = rj.simulate(mat, sc.replace(linear=linear))
        assert res.stats["linear"] == linear and "linear = " in res.stats["linear_reason"]
        out[linear] = res
    return out["banded"], out["sparse"]


@pytest.mark.parametrize(
    "mode, kinematics",
    [
        pytest.param(rj.QuasiStatic(), "small", id="qs-small"),
        pytest.param(rj.Dynamic(mass="consistent"), "small", id="dyn-consistent", marks=pytest.mark.extended),
        pytest.param(rj.QuasiStatic(), "finite", id="qs-finite", marks=pytest.mark.extended),
    ],
)
def test_simulations_equal_the_banded_ones(flat_mesh, mode, kinematics):
    """Push, hold, release with the κ switch: force, displacements and step counts of
    the sparse backend equal the banded one's (1e-8 of the peak)."""
    prot = rj.push_hold_release(1e-3, 1.2, 2.0, 8.0)  # 8 % strain
    body = rj.Body(thickness=0.03, density=1000.0, kinematics=kinematics)
    sc = rj.flat_compression(flat_mesh, prot, body=body, mode=mode, ts=np.linspace(0, 8, 17))
    b, s = _simulations(sc, rj.Material.preset("clay"))
    assert rel_err(s.force, b.force) <= 1e-8
    assert rel_err(s.u, b.u) <= 1e-8
    assert int(s.num_steps) == int(b.num_steps)


@pytest.mark.extended  # ~1 min: contact with Coulomb friction and a 3D box
@pytest.mark.parametrize("example", ["block_push_coulomb.toml", "box_clay_3d.toml"])
def test_examples_equal_the_banded_ones(example):
    """A sliding Coulomb contact (nonsymmetric mixed rows, contact events) and the 3D
    box: the sparse backend's force and displacements equal the banded one's (1e-8)."""
    loaded = load_scenario(Path(__file__).parents[1] / "examples" / example)
    b, s = _simulations(loaded.scenario, loaded.material)
    assert rel_err(s.force, b.force) <= 1e-8
    assert rel_err(s.u, b.u) <= 1e-8


@pytest.mark.extended  # ~1.5 min: a reverse-mode gradient compiled for both backends
def test_gradient_of_a_simulation_through_the_sparse_backend(flat_mesh):
    """d(Σ force²)/dE₁ of a quasi-static push, hold and release, reverse mode through the
    sparse solves: equal to the banded backend's (1e-8) and to a central difference (1e-6)."""
    prot = rj.push_hold_release(1e-3, 1.0, 1.0, 4.0)
    sc = rj.flat_compression(flat_mesh, prot, body=rj.Body(thickness=0.03), ts=9, rtol=1e-9)
    base = rj.Material.preset("clay")

    def loss(scenario, e1):
        m = rj.Material(base.poisson, jnp.stack([e1, base.E[1]]), base.c, base.alpha)
        return jnp.sum(rj.simulate(m, scenario).force ** 2)

    e = float(base.E[0])
    sparse = sc.replace(linear="sparse")
    g = {lin: float(jax.jit(jax.grad(lambda x, s=s: loss(s, x)))(e)) for lin, s in (("banded", sc), ("sparse", sparse))}
    h = 1e-4 * e
    fd = float((loss(sparse, e + h) - loss(sparse, e - h)) / (2 * h))
    assert g["sparse"] == pytest.approx(g["banded"], rel=1e-8)
    assert g["sparse"] == pytest.approx(fd, rel=1e-6) and abs(fd) > 0


def test_scenario_files_choose_the_backend(tmp_path):
    text = (Path(__file__).parents[1] / "examples" / "clay_flat.toml").read_text()
    path = tmp_path / "s.toml"
    path.write_text(text.replace("[solver]", '[solver]\nlinear = "sparse"'))
    sc = load_scenario(path).scenario
    assert sc.discretisation.layout.name == "sparse" and sc.options.linear == rj.Sparse()
    path.write_text(text.replace("[solver]", '[solver]\nlinear = "dense"'))
    with pytest.raises(Exception, match="linear"):
        load_scenario(path)
