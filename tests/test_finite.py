"""Finite kinematics: objectivity, the neo-Hookean closed form, the small-strain limit,
dissipation, dynamic vs quasi-static, gradients and vmap."""

import dataclasses

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import rel_err
from scipy.optimize import brentq

import rheojax as rj
from rheojax.fe import Finite, Small
from rheojax.fe import _hyperelastic as hy
from rheojax.fe._linear import linear_from
from rheojax.sim import Discretisation

FROZEN = dict(E=[3e4, 7e4], c=[1e15, 1e15])  # viscous branches frozen: elastic limit


def _elements(mesh, linear="auto"):
    choice = linear_from(linear)
    disc = Discretisation.build(mesh, rj.Body(), choice)
    return disc.asm, disc.layout, disc.elements


def _held_sample(mesh, linear="auto"):
    """A 2D sample held on its bottom and top edges (every dof): the discretisation,
    the top nodes, the constrained dofs and the free-dof mask."""
    asm, layout, el = _elements(mesh, linear)
    X = mesh.nodes
    bottom, top = np.flatnonzero(X[:, 1] < 1e-12), np.flatnonzero(X[:, 1] > X[:, 1].max() - 1e-12)
    cdofs = np.sort(np.r_[2 * bottom, 2 * bottom + 1, 2 * top, 2 * top + 1])
    free = np.ones(asm.n_dof)
    free[cdofs] = 0.0
    return asm, layout, el, top, cdofs, free


@pytest.mark.parametrize("dim", [2, 3])
def test_rigid_rotation_is_stress_free(dim):
    """u = (R - I)X on every node, 90°: the finite-strain nodal forces (the reactions of
    a body held on every dof) vanish; the small-strain ones do not."""
    mesh = rj.mesh.rectangle(0.03, 0.015, 6, 3) if dim == 2 else rj.mesh.box(0.02, 0.02, 0.01, 2, 2, 2)
    asm, _, el = _elements(mesh)
    gl, gm = rj.lame_factors(0.3)
    E = jnp.array([3e4, 7e4])
    R = np.eye(dim)
    R[:2, :2] = [[0.0, -1.0], [1.0, 0.0]]
    u = jnp.asarray(((R - np.eye(dim)) @ mesh.nodes.T).T.ravel())
    xi = jnp.zeros((2, el.n_elements, hy.n_components(dim)))
    finite = np.abs(hy.internal_force(el, u, xi, E * gm, E * gl)).max()
    small = np.abs(asm.dense(asm.stiffness(gl, gm)) @ np.asarray(u) * float(E.sum())).max()
    assert small > 1.0  # N: a rotation strains a small-strain body
    assert finite <= 1e-9 * small


@pytest.mark.parametrize("finite", [False, True])
def test_peak_strain_equals_the_eigenvalues_of_the_strain(finite):
    """The peak principal strain (2D: closed-form eigenvalues) equals the largest
    |eigenvalue| of the linearised strain / the Hencky strain from LAPACK's eigvalsh,
    element by element (random displacements up to 30 % strain; a uniaxial stretch,
    whose eigenvalues are apart; a rigid translation, whose are repeated), and its
    gradient is finite at u = 0."""
    mesh = rj.mesh.rectangle(0.03, 0.015, 6, 3)
    _, _, el = _elements(mesh)
    rng = np.random.default_rng(4)
    X = mesh.nodes
    fields = [
        rng.normal(scale=0.3 * 0.005 / 2, size=X.shape),
        np.c_[0.2 * X[:, 0], 0.0 * X[:, 1]],
        np.tile([1e-3, -2e-3], (len(X), 1)),
    ]
    for f in fields:
        u = jnp.asarray(f.ravel())
        H = hy._gradient(jnp.asarray(el.G), hy._nodal(el, u))
        if finite:
            F = jnp.eye(3) + H
            e = 0.5 * np.log(np.linalg.eigvalsh(np.asarray(jnp.swapaxes(F, -1, -2) @ F)))
        else:
            e = np.linalg.eigvalsh(np.asarray(0.5 * (H + jnp.swapaxes(H, -1, -2))))
        ref = np.abs(e).max()
        got = float(hy.peak_strain(el, u, finite))
        assert abs(got - ref) <= 1e-12 * max(ref, 1e-3)
    g = jax.grad(lambda u: hy.peak_strain(el, u, finite))(jnp.zeros(2 * mesh.n_nodes))
    assert np.all(np.isfinite(np.asarray(g)))


def _random_states(dim, m=200, seed=0):
    rng = np.random.default_rng(seed)
    H = rng.normal(scale=0.4, size=(m, 3, 3))
    if dim == 2:
        H[:, 2, :] = 0.0
        H[:, :, 2] = 0.0
    F = np.eye(3) + H
    F[np.linalg.det(F) < 0.2] = np.eye(3)
    A = rng.normal(scale=0.3, size=(m, 3, 3))
    if dim == 2:
        A[:, 2, :2] = A[:, :2, 2] = 0.0
    Cvi = np.eye(3) + 0.5 * (A + np.swapaxes(A, 1, 2))
    Cvi[np.linalg.eigvalsh(Cvi)[:, 0] < 0.2] = np.eye(3)
    return jnp.asarray(F), jnp.asarray(Cvi)


@pytest.mark.parametrize("dim", [2, 3])
def test_flow_is_objective_and_dissipative(dim):
    """For random large deformations and viscous states: the branch dissipation
    τ : D⁻¹ : τ is ≥ 0; superposing a rotation Q (F -> QF) leaves the flow of the
    reference variable C_v⁻¹ and the energy unchanged."""
    F, Cvi = _random_states(dim)
    gl, gm = rj.lame_factors(0.3)
    _, tau, A = hy._flow_tensors(F, Cvi, gl, gm)  # noqa: SLF001 - the local law itself
    assert float(jnp.min(jnp.sum(tau * A, axis=(-2, -1)))) >= 0.0
    th = 0.7
    Q = jnp.eye(3).at[:2, :2].set(jnp.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]]))
    if dim == 3:
        Q = Q @ jnp.array([[1.0, 0, 0], [0, np.cos(0.4), -np.sin(0.4)], [0, np.sin(0.4), np.cos(0.4)]])

    def cdot(F):
        b, _, A = hy._flow_tensors(F, Cvi, gl, gm)  # noqa: SLF001
        Finv = jnp.linalg.inv(F)
        return Finv @ (A @ b) @ jnp.swapaxes(Finv, -1, -2)

    assert rel_err(cdot(Q @ F), cdot(F)) <= 1e-12
    psi = hy._neo_hookean(F, Cvi, 1.0, 2.0)  # noqa: SLF001
    assert rel_err(hy._neo_hookean(Q @ F, Cvi, 1.0, 2.0), psi) <= 1e-12  # noqa: SLF001


def _homogeneous(dim, strain=0.45, n=(4, 2)):
    """Symmetry planes on x = 0 (and y = 0 in 3D), the bottom on rollers, a frictionless
    plate pushing the top down by ``strain`` of the height in 1 s."""
    if dim == 2:
        mesh = rj.mesh.rectangle(0.02, 0.01, *n)
    else:
        mesh = rj.mesh.box(0.01, 0.01, 0.01, 2, 2, 2)
    up = dim - 1
    X = mesh.nodes
    height = X[:, up].max()
    cons = [rj.fixed(f"sym{a}", np.flatnonzero(np.abs(X[:, a]) < 1e-12), (a,)) for a in range(dim)]
    top = np.flatnonzero(np.abs(X[:, up] - height) < 1e-12)
    traj = rj.Trajectory([0.0, 1.0], [0.0, -strain * height])
    cons.append(rj.prescribed("plate", top, traj, axis=up))
    sc = rj.Scenario.build(
        mesh, cons, 1.0, body=rj.Body(kinematics=Finite()), force_on="plate", ts=np.linspace(0, 1, 6)
    )
    return mesh, sc, height


def _neo_hookean_force(dim, stretch, E, nu, area):
    """Plate force of a homogeneous neo-Hookean block, F = diag(a, (a,) b, 1): the
    lateral stretch a from P_11 = 0 (free lateral faces)."""
    gl, gm = rj.lame_factors(nu)
    mu, lam = E * gm, E * gl
    k = dim - 1  # number of free lateral directions
    b = stretch
    a = brentq(lambda a: mu * (a - 1 / a) + lam * np.log(a**k * b) / a, 0.3, 5.0)
    return -(mu * (b - 1 / b) + lam * np.log(a**k * b) / b) * area, a


# 2D in the fast tier: the same law (3D here), and the 2D tests below
@pytest.mark.parametrize("dim", [pytest.param(2, marks=pytest.mark.slow), 3])
def test_homogeneous_compression_equals_neo_hookean_closed_form(dim):
    """45 % compression, branches frozen: the plate force at every save time equals the
    closed form, the lateral stretch too, and J is the same in every element."""
    mesh, sc, height = _homogeneous(dim)
    mat = rj.Material(0.3, **FROZEN)
    res = rj.simulate(mat, sc)
    area = 0.02 if dim == 2 else 1e-4
    for k, t in enumerate(np.asarray(res.ts)):
        b = 1.0 - 0.45 * t
        F_ref, a = _neo_hookean_force(dim, b, 1e5, 0.3, area)
        assert float(res.force[k]) == pytest.approx(F_ref, rel=1e-8, abs=1e-9)
        width = mesh.nodes[:, 0].max()
        assert float(res.u[k, :, 0].max()) == pytest.approx((a - 1) * width, rel=1e-8, abs=1e-15)
        assert float(res.min_jacobian[k]) == pytest.approx(a ** (dim - 1) * b, rel=1e-9)
    # 45 % is far from linear: the small-strain model is 2x off by then
    lin = rj.simulate(mat, sc.replace(body=rj.Body(kinematics=Small())))
    assert float(res.force[-1]) > 1.4 * float(lin.force[-1])


def test_finite_plane_stress_is_refused():
    with pytest.raises(rj.ScenarioError, match="plane stress"):
        rj.Body(plane="stress", kinematics="finite")
    with pytest.raises(rj.ScenarioError, match="kinematics"):
        rj.Body(kinematics="large")


@pytest.fixture(scope="module")
def flat():
    return rj.mesh.rectangle(0.03, 0.015, 12, 6)


def _flat(mesh, push, mode, kin, **kw):
    prot = rj.push_hold_release(1e-3, push, 5.0, 20.0)
    return rj.flat_compression(
        mesh, prot, body=rj.Body(thickness=0.03, kinematics=kin), mode=mode, ts=np.linspace(0, 20, 41), **kw
    )


def _limit_difference(mesh, mode, push):
    mat = rj.Material.preset("clay")
    # pushes of micrometres last milliseconds: the constraints must follow them (ψ ≫ 1/phase)
    small = rj.simulate(mat, _flat(mesh, push, mode, "small", psi=1e5))
    fin = rj.simulate(mat, _flat(mesh, push, mode, "finite", psi=1e5))
    sel = np.asarray(small.ts) > (0.05 if isinstance(mode, rj.Dynamic) else -1.0)
    assert np.all(np.asarray(fin.kappa)[np.asarray(fin.ts) > 10.0 + push] == -1.0)  # switched
    return rel_err(fin.force[sel], small.force[sel]), rel_err(fin.u, small.u, ref=push * 1e-3)


@pytest.mark.slow  # the extended tier checks the limit with a contact plate
@pytest.mark.parametrize("mode", [rj.QuasiStatic(), rj.Dynamic()], ids=["qs", "dyn"])
def test_small_strain_limit_with_the_switch(flat, mode):
    """Pushed by 1e-4 of the height (1.5 µm; switching at the release): finite equals
    small to ≤ 1e-4 of the peak force over push, hold, release and recovery, and to
    ≤ 1e-4 of the push in the displacements."""
    df, du = _limit_difference(flat, mode, 1.5e-3)
    assert df <= 1e-4 and du <= 1e-4


@pytest.mark.slow
def test_small_strain_difference_is_of_the_order_of_the_strain(flat):
    """The finite-small difference is the geometric nonlinearity: 4x the push, 2-8x the
    difference (it is first order in the strain)."""
    d1, _ = _limit_difference(flat, rj.QuasiStatic(), 1.5e-3)
    d4, _ = _limit_difference(flat, rj.QuasiStatic(), 6e-3)
    assert 2.0 < d4 / d1 < 8.0


@pytest.mark.extended  # ~1 min (finite strain with a contact instrument)
def test_small_strain_limit_with_contact(flat):
    """The same limit with the plate as a contact instrument (frictionless)."""
    mat = rj.Material.preset("clay")
    out = {}
    for kin in ("small", "finite"):
        traj = rj.Trajectory([0.0, 1.5, 10.0], [[0.0, 0.0], [0.0, -1.5e-6], [0.0, -1.5e-6]])
        inst = rj.rectangle_instrument(
            "plate", (0.015, 0.015 + 0.005), 0.06, 0.01, trajectory=traj, friction="frictionless"
        )
        sc = rj.Scenario.build(
            flat,
            [rj.fixed("bottom", flat.node_set("bottom"))],
            10.0,
            body=rj.Body(thickness=0.03, kinematics=kin),
            instruments=[inst],
            ts=np.linspace(0, 10, 21),
        )
        out[kin] = rj.simulate(mat, sc)
    assert rel_err(out["finite"].force, out["small"].force) <= 1e-4
    assert rel_err(out["finite"].u, out["small"].u, ref=1.5e-6) <= 1e-4


@pytest.mark.slow
def test_dynamic_equals_quasi_static_at_large_strain(flat):
    """40 % compression of flat clay: the dynamic finite-strain model (waves damped)
    gives the quasi-static force over push and hold and the same recovered shape."""
    mat = rj.Material.preset("clay")
    qs = rj.simulate(mat, _flat(flat, 6.0, rj.QuasiStatic(), "finite"))
    dyn = rj.simulate(mat, _flat(flat, 6.0, rj.Dynamic(), "finite"))
    sel = (np.asarray(qs.ts) > 0.1) & (np.asarray(qs.ts) < 11.0)
    assert rel_err(dyn.force[sel], qs.force[sel]) <= 1e-3
    assert rel_err(dyn.u[-1], qs.u[-1], ref=6e-3) <= 1e-3
    assert float(qs.peak_strain.max()) > 0.4 and float(qs.min_jacobian.min()) < 0.6
    # the neo-Hookean body is stiffer in compression than the linear one
    small = rj.simulate(mat, _flat(flat, 6.0, rj.QuasiStatic(), "small"))
    assert float(qs.force.max()) > 1.3 * float(small.force.max())


def test_inverting_push_fails_with_a_message_naming_time_and_element():
    """A plate driven 12 mm into a 10 mm body: the solver rejects the steps that would
    invert elements; when it cannot go on, the error names the time, the element and J
    (no NaN result)."""
    mesh = rj.mesh.rectangle(0.02, 0.01, 4, 2)
    prot = rj.push_hold_release(1e-3, 12.0, 1.0, 14.0)
    sc = rj.flat_compression(mesh, prot, body=rj.Body(kinematics="finite"), max_steps=64)
    with pytest.raises(rj.FiniteStrainError, match=r"t = 9\.\d+ s .*element \d+ .*J = det F = 0\.0"):
        rj.simulate(rj.Material.preset("clay"), sc)


def test_a_finite_strain_contact_run_out_of_events_says_so():
    """A sticking plate that meets a block, presses and withdraws needs several contact
    events; with a budget of one, the finite-strain run stops for want of events, not
    because an element would invert, and the error says which."""
    from rheojax.sim import EventLimitError, Trajectory, halfplane

    W, H = 0.01, 0.005
    block = rj.mesh.rectangle(W, H, 4, 2)
    traj = Trajectory(np.array([0.0, 1.0, 2.0, 3.0]), np.array([[0.0, 0.0], [0.0, -6e-4], [0.0, -6e-4], [0.0, 0.0]]))
    plate = halfplane("plate", (0.0, H + 1e-4), (0.0, -1.0), trajectory=traj, friction="stick")
    sc = rj.Scenario.build(
        block,
        [rj.fixed("base", block.node_set("bottom"), [0, 1])],
        3.0,
        instruments=[plate],
        body=rj.Body(thickness=0.01, kinematics="finite"),
        max_events=1,
        ts=31,
    )
    with pytest.raises(EventLimitError, match=r"max_events = 1 .* t = 0\.9 s of 3 s"):
        rj.simulate(rj.Material.preset("clay"), sc)


def test_a_failed_output_solve_is_not_blamed_on_the_integration(monkeypatch):
    """Where the integration reaches its end but the equilibria for the outputs fail
    from some save time on, the error says so and names that save time (not a step
    limit); the same run without the failure is finite."""
    from rheojax.sim import _finite as fin

    sc = rj.flat_compression(
        rj.mesh.rectangle(0.02, 0.01, 4, 2),
        rj.push_hold_release(1e-3, 2.0, 1.0, 4.0),
        body=rj.Body(kinematics="finite"),
        ts=9,
    )
    mat = rj.Material.preset("clay")
    assert np.all(np.isfinite(np.asarray(rj.simulate(mat, sc).u)))
    jax.clear_caches()  # the simulation is traced again, with the failing outputs
    inner = fin.FiniteQuasiStaticTerm.outputs_from

    def failing_late(self, t, y, start):
        out, warm = inner(self, t, y, start)
        bad = jnp.where(t > 2.2, jnp.nan, 0.0)
        return type(out)(out.u + bad, out.lam + bad, out.reactions + bad), warm

    monkeypatch.setattr(fin.FiniteQuasiStaticTerm, "outputs_from", failing_late)
    with pytest.raises(rj.FiniteStrainError, match=r"integration reached t = 4 s .* save time t = 2\.5 s") as err:
        rj.simulate(mat, sc)
    assert "max_steps" not in str(err.value) and "t = 2 s, the last one solved" in str(err.value)
    jax.clear_caches()


def test_small_strain_run_beyond_ten_percent_warns(flat):
    prot = rj.push_hold_release(1e-3, 3.0, 1.0, 5.0)  # 20 % of the height
    sc = rj.flat_compression(flat, prot, ts=11)
    with pytest.warns(rj.LargeStrainWarning, match="principal strain of 0\\.[2-9]"):
        rj.simulate(rj.Material.preset("clay"), sc)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("linear", ["banded", "sparse"])
def test_closed_form_tangent_equals_the_hessian_of_the_energy(dim, linear):
    """The tangent assembled from the closed-form element Hessians equals jax.hessian of
    the stored energy at a large deformation with viscous strains, per-element moduli
    (a heterogeneous body) and branch weights; and also where an element is inverted
    (J <= 0, where the energy holds ln J at 0), at a state Newton rejects but whose
    tangent a shifted factorisation may still see."""
    mesh = rj.mesh.rectangle(0.02, 0.01, 4, 2) if dim == 2 else rj.mesh.box(0.01, 0.01, 0.01, 2, 2, 1)
    disc = Discretisation.build(mesh, rj.Body(kinematics="finite", volumetric="element"), linear_from(linear))
    el, lay = disc.elements, disc.layout
    rng = np.random.default_rng(3)
    xi = jnp.asarray(0.05 * rng.normal(size=(2, el.n_elements, hy.n_components(dim))))
    mu = jnp.asarray(rng.uniform(1e4, 3e4, size=(2, el.n_elements)))
    lam = jnp.asarray(rng.uniform(2e4, 1e5, size=(2, el.n_elements)))
    w = jnp.asarray(rng.uniform(0.3, 0.9, size=(2, el.n_elements)))

    def W(x):  # the energy is linear in the moduli: weights per element scale them
        return hy.energy(el, x, xi, w * mu, w * lam)

    eye = jnp.eye(el.n_dof)
    for scale, inverted in ((0.05, False), (0.6, True)):
        u = jnp.asarray(scale * mesh.nodes.max() * rng.normal(size=el.n_dof))
        assert bool(jnp.any(hy.jacobians(el, u) <= 0)) == inverted
        K = hy.tangent_matrix(el, lay, u, xi, mu, lam, w)
        dense = np.asarray(jax.vmap(lambda e, K=K: lay.matvec(K, e))(eye))
        H = np.asarray(jax.hessian(W)(u))
        assert rel_err(dense, H) <= 1e-12
        assert np.abs(H).max() > 10.0  # a real tangent (N/m), not zeros


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("linear", ["banded", "sparse"])
def test_closed_form_dashpot_matrix_equals_the_jacobian_of_the_dashpot_force(dim, linear):
    """The dashpot matrix assembled in closed form equals the Jacobian in v of the
    dashpot force (autodiff of the dissipation potential) at a large deformation, with
    per-element viscosities and Poisson factors, and where an element is inverted."""
    mesh = rj.mesh.rectangle(0.02, 0.01, 4, 2) if dim == 2 else rj.mesh.box(0.01, 0.01, 0.01, 2, 2, 1)
    disc = Discretisation.build(mesh, rj.Body(kinematics="finite", volumetric="element"), linear_from(linear))
    el, lay = disc.elements, disc.layout
    rng = np.random.default_rng(5)
    c = jnp.asarray(rng.uniform(5.0, 50.0, size=el.n_elements))
    gl = jnp.asarray(rng.uniform(0.5, 2.0, size=el.n_elements))
    gm = jnp.asarray(rng.uniform(0.2, 0.5, size=el.n_elements))
    v = jnp.zeros(el.n_dof)
    eye = jnp.eye(el.n_dof)
    for scale, inverted in ((0.05, False), (0.6, True)):
        u = jnp.asarray(scale * mesh.nodes.max() * rng.normal(size=el.n_dof))
        assert bool(jnp.any(hy.jacobians(el, u) <= 0)) == inverted
        C = hy.dashpot_matrix(el, lay, u, c, gl, gm)
        dense = np.asarray(jax.vmap(lambda e, C=C: lay.matvec(C, e))(eye))
        H = np.asarray(jax.jacfwd(lambda x, u=u: hy.dashpot_force(el, u, x, c, gl, gm))(v))
        assert rel_err(dense, H) <= 1e-12
        assert np.abs(H).max() > 0.1  # a real damping matrix (~0.1-1 N s/m here), not zeros


@pytest.mark.parametrize("linear", ["banded", "sparse", "iterative"])
def test_release_of_a_prestressed_body_with_an_indefinite_tangent(linear):
    """A slender bar (10:1) compressed by 20 % along its axis and let go: at that state
    the tangent is indefinite (compression beyond the Euler load), so plain Newton has
    no descent direction and the Cholesky factorisation fails (the iterative backend's
    set-up finds the negative curvature). The shifted Newton must still reach the
    stress-free equilibrium u = 0 of the bar clamped at x = 0, with every linear-solver
    backend."""
    from rheojax.fe._equilibrium import EquilibriumParams, EquilibriumProblem, solve_equilibrium

    mesh = rj.mesh.rectangle(0.1, 0.01, 20, 2)
    disc = Discretisation.build(mesh, rj.Body(), linear_from(linear))
    asm, layout, el = disc.asm, disc.layout, disc.elements
    X = mesh.nodes
    u0 = jnp.asarray(np.stack([-0.2 * X[:, 0], 0.06 * X[:, 1]], axis=1).ravel())
    clamp = np.flatnonzero(X[:, 0] < 1e-12)
    cdofs = np.sort(np.r_[2 * clamp, 2 * clamp + 1])
    free = np.ones(asm.n_dof)
    free[cdofs] = 0.0
    gl, gm = rj.lame_factors(0.3)
    E = jnp.array([1e5])
    p = EquilibriumParams(
        jnp.zeros((1, el.n_elements, hy.n_components(2))), E * gm, E * gl, jnp.zeros(asm.n_dof), jnp.zeros(len(cdofs))
    )
    prob = EquilibriumProblem(el, layout, jnp.asarray(free), cdofs, 1e-12, 60)
    Kt = hy.tangent_matrix(el, layout, u0, p.xi, p.mu, p.lam)
    K = jax.hessian(lambda u: hy.energy(el, u, p.xi, p.mu, p.lam))(u0)
    f = np.flatnonzero(free)
    assert np.linalg.eigvalsh(np.asarray(K)[np.ix_(f, f)])[0] < 0.0  # indefinite at the start
    assert not bool(layout.factor_ok(layout.factor_matrix(Kt, prob.free)))  # plain Cholesky fails
    u, _, ok, it, _ = solve_equilibrium(p, u0, problem=prob)
    assert bool(ok)
    assert float(jnp.max(jnp.abs(u))) <= 1e-10
    assert int(it) < 60


def test_newton_started_with_an_earlier_factorisation_reaches_the_same_equilibrium():
    """Modified Newton: a solve started with the factorisation of an earlier, nearby
    solve (another plate position, relaxed branches) keeps it -- no refactorisation --
    and converges to the equilibrium a fresh solve finds (1e-10 of the displacement
    scale); started from a far state (twice the push) it refactorises and still does."""
    from rheojax.fe._equilibrium import EquilibriumParams, EquilibriumProblem, solve_equilibrium

    asm, layout, el, top, cdofs, free = _held_sample(rj.mesh.rectangle(0.03, 0.015, 8, 4))
    gl, gm = rj.lame_factors(0.3)
    E = jnp.array([2e5, 1e5])
    nc = hy.n_components(2)

    def params(push, relax):
        d = np.zeros(asm.n_dof)
        d[2 * top + 1] = -push
        xi = relax * jnp.ones((2, el.n_elements, nc)) * jnp.array([-0.01, 0.02, 0.0, 0.005])[:nc]
        return EquilibriumParams(xi, E * gm, E * gl, jnp.zeros(asm.n_dof), jnp.asarray(d[cdofs]))

    prob = EquilibriumProblem(el, layout, jnp.asarray(free), cdofs, 1e-10 * 3e-3, 40)
    u_a, start_a, ok_a, _, _ = solve_equilibrium(params(3e-3, 0.0), jnp.zeros(asm.n_dof), problem=prob)
    assert bool(ok_a)
    p_b = params(3.1e-3, 0.3)
    u_fresh, _, ok_f, _, _ = solve_equilibrium(p_b, u_a, problem=prob)
    u_kept, start_b, ok_k, _, _ = solve_equilibrium(p_b, u_a, problem=prob, start=start_a)
    assert bool(ok_f) and bool(ok_k)
    assert float(jnp.max(jnp.abs(u_kept - u_fresh))) <= 1e-10 * 3e-3
    assert np.array_equal(np.asarray(start_b.fac.Sinv), np.asarray(start_a.fac.Sinv))  # not refactorised
    p_c = params(6e-3, 0.0)
    u_far, start_c, ok_c, _, _ = solve_equilibrium(p_c, u_a, problem=prob, start=start_a)
    u_ref, _, _, _, _ = solve_equilibrium(p_c, u_a, problem=prob)
    assert bool(ok_c) and float(jnp.max(jnp.abs(u_far - u_ref))) <= 1e-10 * 3e-3
    assert not np.array_equal(np.asarray(start_c.fac.Sinv), np.asarray(start_a.fac.Sinv))  # refactorised


def test_newton_stops_within_its_tolerance_of_the_equilibrium():
    """Modified Newton with a kept factorisation converges linearly, and stops where
    the estimated distance left, ρ/(1-ρ)·|δ|, is below the tolerance: at every
    tolerance from 1e-5 to 1e-11 of the displacement scale the result lies within it
    of the equilibrium (solved to 1e-14), and a looser tolerance never takes more
    iterations."""
    from rheojax.fe._equilibrium import EquilibriumParams, EquilibriumProblem, solve_equilibrium

    asm, layout, el, top, cdofs, free = _held_sample(rj.mesh.rectangle(0.03, 0.015, 8, 4))
    gl, gm = rj.lame_factors(0.3)
    E = jnp.array([2e5, 1e5])
    nc = hy.n_components(2)
    scale = 3e-3

    def params(push, relax):
        d = np.zeros(asm.n_dof)
        d[2 * top + 1] = -push
        xi = relax * jnp.ones((2, el.n_elements, nc)) * jnp.array([-0.01, 0.02, 0.0, 0.005])[:nc]
        return EquilibriumParams(xi, E * gm, E * gl, jnp.zeros(asm.n_dof), jnp.asarray(d[cdofs]))

    def problem(tol):
        return EquilibriumProblem(el, layout, jnp.asarray(free), cdofs, tol * scale, 60)

    u_a, start_a, _, _, _ = solve_equilibrium(params(scale, 0.0), jnp.zeros(asm.n_dof), problem=problem(1e-10))
    p_b = params(1.2 * scale, 0.5)
    exact, _, ok, _, _ = solve_equilibrium(p_b, u_a, problem=problem(1e-14))
    assert bool(ok)
    iterations = []
    for tol in (1e-11, 1e-9, 1e-7, 1e-5):
        u, start_b, ok, it, _ = solve_equilibrium(p_b, u_a, problem=problem(tol), start=start_a)
        assert bool(ok)
        assert int(start_b.factorisations) == int(start_a.factorisations)  # linear convergence throughout
        assert float(jnp.max(jnp.abs(u - exact))) <= tol * scale
        iterations.append(int(it))
    assert iterations == sorted(iterations, reverse=True) and iterations[0] > iterations[-1]


@pytest.mark.parametrize("linear", ["banded", "sparse"])
def test_a_non_finite_guess_fails_at_once_without_factorising(linear):
    """The later stages of a Runge-Kutta step whose earlier stage failed hand Newton a
    non-finite guess: the solve reports failure after no iteration and no
    factorisation, on both backends, and a finite guess after it still converges
    with the factorisation handed on (the pool counts PARDISO's numeric ones)."""
    from rheojax.fe._equilibrium import EquilibriumParams, EquilibriumProblem, solve_equilibrium

    asm, layout, el, top, cdofs, free = _held_sample(rj.mesh.rectangle(0.03, 0.015, 6, 3), linear)
    gl, gm = rj.lame_factors(0.3)
    E = jnp.array([2e5, 1e5])
    d = np.zeros(asm.n_dof)
    d[2 * top + 1] = -2e-3
    xi = jnp.zeros((2, el.n_elements, hy.n_components(2)))
    p = EquilibriumParams(xi, E * gm, E * gl, jnp.zeros(asm.n_dof), jnp.asarray(d[cdofs]))
    prob = EquilibriumProblem(el, layout, jnp.asarray(free), cdofs, 1e-10 * 2e-3, 40)
    u_ok, start, ok, _, _ = solve_equilibrium(p, jnp.zeros(asm.n_dof), problem=prob)
    assert bool(ok)
    pool = getattr(layout, "pool", None)
    before = None if pool is None else pool.factorisations
    bad = jnp.zeros(asm.n_dof).at[3].set(jnp.nan)
    u, start_bad, ok_bad, it, _ = solve_equilibrium(p, bad, problem=prob, start=start)
    assert not bool(ok_bad) and int(it) == 0
    assert int(start_bad.factorisations) == int(start.factorisations)
    if pool is not None:
        assert pool.factorisations == before
    u_again, _, ok_again, _, _ = solve_equilibrium(p, u_ok, problem=prob, start=start_bad)
    assert bool(ok_again) and float(jnp.max(jnp.abs(u_again - u_ok))) <= 1e-10 * 2e-3


def _push_term():
    """The quasi-static finite-strain term of a small push's first segment, the
    segment and the initial state."""
    from rheojax.sim._simulate import operators

    mesh = rj.mesh.rectangle(0.03, 0.015, 6, 3)
    prot = rj.push_hold_release(1e-3, 4.0, 2.0, 10.0)
    sc = rj.flat_compression(mesh, prot, body=rj.Body(kinematics="finite"), ts=11)
    ops = operators(rj.Material.preset("clay"), sc)
    mode = sc.mode
    seg = sc.schedule.segments[0]
    term = mode.term(ops, mode.prepare(ops), seg.kappa, seg.view(sc.constraints), {})
    return term, seg, mode.initial_state(ops)


def test_outputs_along_the_save_times_equal_the_outputs_at_each():
    """The quasi-static finite-strain outputs computed along the save times (each
    equilibrium started with the factorisation of the one before) equal those solved
    afresh at every save time, to the Newton tolerance."""
    term, seg, y0 = _push_term()
    ts = jnp.asarray(seg.ts)
    # states along the push: u a linear guess, ξ growing
    ys = jax.vmap(lambda t: type(y0)(xi=y0.xi + 1e-3 * t, u=y0.u))(ts)
    along, warm = term.outputs_along(ts, ys)
    assert int(warm.solves) == len(ts) and int(warm.newton.iterations) >= len(ts)
    each = jax.vmap(lambda t, y: term.outputs(t, y, None))(ts, ys)
    scale = float(jnp.max(jnp.abs(each.u)))
    assert float(jnp.max(jnp.abs(along.u - each.u))) <= 1e-9 * scale
    assert rel_err(along.lam, each.lam) <= 1e-7


def _blank_warm(n):
    from rheojax.fe._equilibrium import EquilibriumParams, EquilibriumProblem
    from rheojax.sim._finite import Warm

    asm, layout, el, _, cdofs, free = _held_sample(rj.mesh.rectangle(0.03, 0.015, 2, 1))
    xi = jnp.zeros((2, el.n_elements, hy.n_components(2)))
    p = EquilibriumParams(xi, jnp.ones(2), jnp.ones(2), jnp.zeros(asm.n_dof), jnp.zeros(len(cdofs)))
    newton = EquilibriumProblem(el, layout, jnp.asarray(free), cdofs, 1e-12, 5).blank_start(jnp.zeros(asm.n_dof), p)
    return Warm.blank(newton, n, jnp.result_type(float))


def test_warm_start_extrapolates_the_last_equilibria():
    """The next Newton start: the state's u while no equilibrium is known, the newest
    alone, the line through two, the parabola through three, the cubic through four
    (exact for a cubic path, within 1e-12); a fifth drops the oldest, a solve at the
    newest time replaces it, a failed one is dropped, and an inadmissible
    extrapolation (an inverted element) gives way to the newest equilibrium."""
    from rheojax.sim._finite import Warm

    def path(t):
        return jnp.array([1.0 + 2.0 * t - 0.5 * t**2, -3.0 * t**2 + t**3, 0.25 + t])

    def through(ts, t):  # the Lagrange polynomial through path at ts, at t
        ts = np.asarray(ts)
        w = [np.prod([(t - ts[j]) / (ts[i] - ts[j]) for j in range(len(ts)) if j != i]) for i in range(len(ts))]
        return sum(wi * path(ti) for wi, ti in zip(w, ts, strict=True))

    yes, fallback = (lambda u: jnp.asarray(True)), jnp.full(3, 7.0)
    w = _blank_warm(3)
    assert Warm.ORDER == 3 and w.t.shape == (4,)
    assert np.array_equal(np.asarray(w.guess(0.3, fallback, yes)), np.asarray(fallback))
    w = w.after(w.newton, 0.0, path(0.0), jnp.asarray(True))
    assert np.allclose(w.guess(0.3, fallback, yes), path(0.0), rtol=0, atol=1e-14)
    w = w.after(w.newton, 0.5, path(0.5), jnp.asarray(True))
    line = path(0.5) + (path(0.5) - path(0.0)) / 0.5 * (0.8 - 0.5)
    assert np.allclose(w.guess(0.8, fallback, yes), line, rtol=0, atol=1e-12)
    # a failed solve changes nothing; one at the newest time replaces it
    failed = w.after(w.newton, 0.7, jnp.full(3, jnp.nan), jnp.asarray(False))
    assert int(failed.known) == 2 and np.array_equal(np.asarray(failed.u), np.asarray(w.u))
    moved = w.after(w.newton, 0.5, path(0.5) + 1.0, jnp.asarray(True))
    assert int(moved.known) == 2 and np.allclose(moved.newest[1], path(0.5) + 1.0)
    w = w.after(w.newton, 1.0, path(1.0), jnp.asarray(True))
    assert int(w.known) == 3
    assert np.allclose(w.guess(1.4, fallback, yes), through([0.0, 0.5, 1.0], 1.4), rtol=0, atol=1e-12)
    w = w.after(w.newton, 1.2, path(1.2), jnp.asarray(True))
    w = w.after(w.newton, 1.5, path(1.5), jnp.asarray(True))  # the oldest (t = 0) drops out
    assert int(w.known) == 4 and np.allclose(w.t, [0.5, 1.0, 1.2, 1.5])
    for t in (1.6, 2.1, 0.9):
        assert np.allclose(w.guess(t, fallback, yes), path(t), rtol=0, atol=1e-12)
    no = lambda u: jnp.asarray(False)  # noqa: E731
    assert np.allclose(w.guess(1.7, fallback, no), path(1.5), rtol=0, atol=1e-14)


def test_warm_start_does_not_extrapolate_across_a_kink():
    """Only the equilibria on the forcing's current piece (from its last kink on) enter
    the extrapolation: after a kink at the newest equilibrium the guess is that
    equilibrium, after one more the line through the two on the piece; an equilibrium
    a rounding error before the kink (where a clipped step ends) counts as on it; and
    the term's last kink before t is the segment's, none before the first."""

    def path(t):  # a push to t = 1, a hold after it
        return jnp.array([1.0, -2.0, 0.5]) * jnp.minimum(t, 1.0) + jnp.array([0.0, 0.1, 0.0]) * jnp.maximum(t - 1.0, 0)

    yes, fallback = (lambda u: jnp.asarray(True)), jnp.full(3, 7.0)
    w = _blank_warm(3)
    for t in (0.0, 0.5, np.nextafter(1.0, 0.0)):
        w = w.after(w.newton, t, path(t), jnp.asarray(True))
    assert np.allclose(w.guess(1.5, fallback, yes, 1.0), path(1.0), rtol=0, atol=1e-14)
    # without the kink: the old rate, 50 % past the push
    assert np.allclose(w.guess(1.5, fallback, yes), 1.5 * path(1.0), rtol=0, atol=1e-12)
    w = w.after(w.newton, 1.5, path(1.5), jnp.asarray(True))
    assert np.allclose(w.guess(2.0, fallback, yes, 1.0), path(2.0), rtol=0, atol=1e-12)

    term, seg, _ = _push_term()
    assert term.kinks == seg.kinks == (4.0,)  # the push's end, inside the first segment
    kinked = dataclasses.replace(term, kinks=(1.0, 3.0))
    assert float(kinked.last_kink(1.0)) == -np.inf and float(kinked.last_kink(np.nextafter(1.0, 2.0))) == -np.inf
    assert float(kinked.last_kink(1.5)) == 1.0 and float(kinked.last_kink(9.0)) == 3.0
    assert float(term.last_kink(4.5)) == 4.0


def test_a_quasi_static_finite_step_ends_on_the_equilibrium():
    """A step of the quasi-static finite-strain integrator leaves the state's u, the
    next Newton start, on the equilibrium at the step's end state (to the Newton
    tolerance)."""
    term, _, y0 = _push_term()
    solver = term.solver()
    state = solver.init(term, 0.0, 1.5, y0, None)
    y = y0
    for t0, t1 in ((0.0, 1.5), (1.5, 3.0)):
        y, _, _, state, result = solver.step(term, t0, t1, y, None, state, False)
        assert result == diffrax.RESULTS.successful
        u_star = term.solve(t1, y)[0]
        assert float(jnp.max(jnp.abs(y.u * term.su - u_star))) <= 1e-9 * 4e-3


def test_result_stats_count_the_equilibrium_solves(monkeypatch):
    """``Result.stats`` of a quasi-static finite-strain run counts the solves of the
    integration and of the outputs, their Newton iterations and factorisations:
    equal to a count taken at every solve as it runs; a small-strain run has none."""
    from rheojax.sim import _finite as fin

    rows = []
    inner = fin.solve_equilibrium

    def counting(p, guess, *, problem, start=None):
        out = inner(p, guess, problem=problem, start=start)
        if start is not None:  # a segment start's re-equilibration is not counted
            note = lambda it, a, b: rows.append((int(it), int(a) - int(b)))  # noqa: E731
            jax.debug.callback(note, out[3], out[1].factorisations, start.factorisations)
        return out

    monkeypatch.setattr(fin, "solve_equilibrium", counting)
    mesh = rj.mesh.rectangle(0.03, 0.015, 6, 3)
    prot = rj.push_hold_release(1e-3, 4.0, 2.0, 10.0)
    sc = rj.flat_compression(mesh, prot, body=rj.Body(thickness=0.03, kinematics="finite"), ts=11)
    stats = rj.simulate(rj.Material.preset("clay"), sc).stats
    c = np.asarray(rows)
    assert stats["newton_solves"] == len(c) > 6 * stats["num_steps"]
    assert stats["newton_iterations"] == int(c[:, 0].sum())
    assert stats["factorisations"] == int(c[:, 1].sum()) >= 1
    small = rj.simulate(rj.Material.preset("clay"), sc.replace(body=rj.Body(thickness=0.03))).stats
    assert "newton_solves" not in small


def test_dynamic_stages_keep_their_factorisation_across_steps():
    """The dynamic finite-strain solver keeps its resolvent (one factorisation of
    M + θC + θ²ΣwK) across steps of equal size while the stage iterations contract
    well: the push factorises fewer times than it takes steps (one factorisation a step
    without the reuse), and its reactions equal those of a run that factorises at every
    step to the solver's tolerance."""
    from rheojax.sim._simulate import operators
    from rheojax.sim._solvers import NewtonESDIRK

    mat = rj.Material.preset("clay")
    sc = rj.flat_compression(
        rj.mesh.rectangle(0.02, 0.01, 6, 3),
        rj.push_hold_release(1e-3, 2.0, 1.0, 4.0),
        body=rj.Body(thickness=0.03, kinematics="finite"),
        mode=rj.Dynamic(mass="lumped"),
    )
    ops = operators(mat, sc)
    mode, sched = sc.mode, sc.schedule
    seg = sched.segments[0]
    term = mode.term(ops, mode.prepare(ops), seg.kappa, seg.view(sched.constraints), {})
    prepared = []

    class Counting(type(term)):
        def prepare(self, theta, ref, args, y0=None):
            jax.debug.callback(lambda th: prepared.append(float(th)), theta)
            return super().prepare(theta, ref, args, y0)

    counting = Counting(**{f.name: getattr(term, f.name) for f in dataclasses.fields(term)})
    y0 = mode.start_segment(counting, mode.initial_state(ops), seg.t0)
    ts = np.linspace(seg.t0, seg.t1, 41)

    def run(solver):
        prepared.clear()
        sol = diffrax.diffeqsolve(
            counting,
            solver,
            seg.t0,
            seg.t1,
            mode.dt0(seg.t0, seg.t1),
            y0,
            saveat=diffrax.SaveAt(ts=jnp.asarray(ts), fn=lambda t, y, args: counting.outputs(t, y, args).reactions),
            stepsize_controller=mode.step_controller(1e-6, 1e-6, np.asarray(seg.kinks)),
            max_steps=100_000,
        )
        return np.asarray(sol.ys), int(sol.stats["num_steps"]), len(prepared)  # steps tried, accepted or not

    kept, steps, n_kept = run(NewtonESDIRK(iterations=3))
    fresh, steps_f, n_fresh = run(NewtonESDIRK(iterations=3, reuse_ratio=-1.0))
    assert n_fresh == steps_f  # one factorisation a step
    assert n_kept < steps - 5
    assert rel_err(kept, fresh) <= 1e-4


def test_dynamic_energy_balance_and_dissipation():
    """Dynamic finite strain, 20 % push and hold with active branches, a parallel dashpot
    and the stiffness-proportional damping: the work of the constraint forces equals
    stored + kinetic energy + the energy dissipated by the branches and the dashpots,
    at every one of 30,001 save times; both dissipation rates are >= 0 throughout.
    (The balance is an identity of the ODE; what remains is the trapezoidal quadrature
    of the powers, O(h²).)"""
    from scipy.integrate import cumulative_trapezoid

    from rheojax.sim._simulate import operators

    mat = rj.Material.preset("clay", c3=2e3)
    sc = rj.flat_compression(
        rj.mesh.rectangle(0.02, 0.01, 6, 3),
        rj.push_hold_release(1e-3, 2.0, 1.0, 4.0),
        body=rj.Body(thickness=0.03, kinematics="finite"),
        mode=rj.Dynamic(mass="lumped"),
        rtol=1e-9,
    )
    ops = operators(mat, sc)
    mode, sched = sc.mode, sc.schedule
    seg = sched.segments[0]  # push and hold, up to the release
    term = mode.term(ops, mode.prepare(ops), seg.kappa, seg.view(sched.constraints), {})
    y0 = mode.start_segment(term, mode.initial_state(ops), seg.t0)
    ts = np.linspace(seg.t0, seg.t1, 30001)

    def powers(t, y, args):
        u, v, xi = y.u * term.su, y.v * term.sv, y.xi
        el = term.el
        return jnp.stack(
            [
                hy.energy(el, u, xi, term.mu, term.lam),
                0.5 * jnp.sum(jnp.asarray(ops.asm.mass_lumped) * v * v),
                jnp.dot(term.outputs(t, y, args).lam.ravel(), v),
                jnp.dot(v, hy.dashpot_force(el, u, v, term.c_v, term.gl, term.gm)),
                hy.dissipation_rate(el, u, xi, term.E, term.r, term.gl, term.gm),
            ]
        )

    sol = diffrax.diffeqsolve(
        term,
        term.solver(),
        seg.t0,
        seg.t1,
        mode.dt0(seg.t0, seg.t1),
        y0,
        saveat=diffrax.SaveAt(ts=jnp.asarray(ts), fn=powers),
        stepsize_controller=mode.step_controller(1e-9, 1e-9, np.asarray(seg.kinks)),
        max_steps=100_000,
    )
    W, K, P, Dd, Db = np.asarray(sol.ys).T
    work = cumulative_trapezoid(P, ts, initial=0.0)
    dissipated = cumulative_trapezoid(Dd + Db, ts, initial=0.0)
    balance = work - (W + K - W[0] - K[0]) - dissipated
    assert work[-1] > 0.01  # J: the plate did work
    assert dissipated[-1] > 0.2 * work[-1]  # and a good part of it was dissipated
    assert np.abs(balance).max() <= 2e-5 * work[-1]
    assert Dd.min() >= 0.0 and Db.min() >= 0.0


@pytest.mark.slow
def test_semicircle_plate_force_converges_under_mesh_refinement():
    """The paper's semicircle (radius 40 mm) pushed 15 mm (37 % of the radius) by a
    frictionless square, finite kinematics: the force converges as the mesh is refined
    (4, 8, 16 rings): the differences shrink (slowly: node-on-face contact on a curved
    surface allows no better) and the 8-ring force is within 2 % of the 16-ring one."""
    peaks = []
    for rings in (4, 8, 16):
        mesh = rj.mesh.semicircle(0.04, rings)
        traj = rj.Trajectory([0.0, 4.0], [[0.0, 0.0], [0.0, -0.0155]])
        square = rj.square("square", (0.0, 0.0905), 0.1, trajectory=traj, friction="frictionless")
        sc = rj.Scenario.build(
            mesh,
            [rj.fixed("bottom", mesh.node_set("bottom"), (0, 1))],
            4.0,
            instruments=[square],
            body=rj.Body(thickness=0.03, kinematics="finite"),
            ts=np.linspace(0.0, 4.0, 9),
        )
        res = rj.simulate(rj.Material.preset("sweets"), sc)
        assert float(jnp.min(res.min_jacobian)) < 0.8  # large strain indeed
        peaks.append(float(res.force[-1]))
    d1, d2 = abs(peaks[1] - peaks[0]), abs(peaks[2] - peaks[1])
    assert d2 < 0.75 * d1
    assert abs(peaks[1] / peaks[2] - 1) <= 0.02


@pytest.mark.slow  # two compilations of a finite-strain push and release (~25 s)
def test_a_run_started_by_its_first_stage_equals_one_started_by_the_mode(monkeypatch):
    """The quasi-static finite-strain driver leaves the first segment's starting
    equilibrium to the first stage of its first step: the push and release equal the
    run that equilibrates first, to the Newton tolerance, with the same steps."""
    from rheojax.sim._finite import FiniteQuasiStaticTerm

    mesh = rj.mesh.rectangle(0.03, 0.015, 6, 3)
    mat = rj.Material.preset("clay")

    def run():
        prot = rj.push_hold_release(1e-3, 4.0, 2.0, 10.0)
        sc = rj.flat_compression(mesh, prot, body=rj.Body(thickness=0.03, kinematics="finite"), ts=11)
        return rj.simulate(mat, sc)

    own = run()
    monkeypatch.setattr(FiniteQuasiStaticTerm, "starts_itself", False)
    moded = run()
    peak = float(jnp.max(jnp.abs(moded.force)))
    np.testing.assert_allclose(np.asarray(own.force), np.asarray(moded.force), rtol=0, atol=1e-9 * peak)
    np.testing.assert_allclose(np.asarray(own.u), np.asarray(moded.u), rtol=0, atol=1e-9 * 1e-3)
    assert int(own.num_steps) == int(moded.num_steps)
    assert float(jnp.max(jnp.abs(own.force[-1]))) < 1e-6 * peak  # released: no plate force
