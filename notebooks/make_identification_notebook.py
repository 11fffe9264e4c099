"""Writes identification_pipeline.ipynb (kept as code so the notebook stays reviewable)."""

import nbformat as nbf

cells = []
md = lambda s: cells.append(nbf.v4.new_markdown_cell(s))  # noqa: E731
code = lambda s: cells.append(nbf.v4.new_code_cell(s))  # noqa: E731

md("""# Identification pipelines: a joint fit driven by optax, and a two-layer body

Two fits on **synthetic data** (rheojax simulations of known materials, with noise added):

1. a **joint fit** of two compression tests (a 5 s and a 2 s push) that share one material, driven by an
   optax optimiser (L-BFGS on ½ Σ r², reverse-mode gradients through every simulation), against
   Levenberg–Marquardt on the same residuals;
2. a **heterogeneous body**: a two-layer sample (soft top, stiff bottom), one material per layer,
   identified from the force *and* the marker tracks: the force alone sees only the layers' combined
   response, the markers see where the body gives.

The meshes are small so that the notebook runs in a few minutes; the API is the same for real meshes.""")
code("""import warnings
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
import matplotlib.pyplot as plt
import optax
import rheojax as rj
from rheojax.estimate import fit_fe
from rheojax.plot import draw_mesh
from rheojax.estimate import synthetic_experiment


def table(rows, header):
    print("".join(f"{h:>16}" for h in header))
    for r in rows:
        print("".join(f"{x:>16.5g}" if isinstance(x, float) else f"{x:>16}" for x in r))""")
md("""## 1. Two push speeds, one material, optax

Two Maxwell branches (E_i; η_i⁺ = c_i + α_i while pushed, η_i⁻ = c_i − α_i after the release) and
Poisson's ratio: seven parameters. The two tests differ only in the push time; each records the plate
force (0.2 % noise) and a marker grid through the hold and the recovery. (With a single branch and no
parallel dashpot the recovery would not depend on η⁻ at all: a free body's only spring unloads at once on
release. The fit would report η⁻ with an infinite standard error.)

`fit_fe` with `optimizer=optax.lbfgs()` minimises ½ Σ r² over both tests; the gradients come in forward
mode, one tangent per parameter (for a few parameters through a long simulation that compiles several times
faster than reverse mode). The test suite checks that it reaches the Levenberg–Marquardt estimate.""")
code("""mesh = rj.mesh.rectangle(0.03, 0.015, 6, 3)
truth = rj.Material(0.3, [3e4, 1e4], [3e5, 2e4], [1e5, 5e3])  # relaxation times 10 s and 2 s while pushed


def experiment(push_time, seed):
    T = push_time + 5.0 + 30.0
    prot = rj.push_hold_release(2e-4, push_time, 5.0, T)  # 1 mm at most: small strain
    sc = rj.flat_compression(mesh, prot, body=rj.Body(thickness=0.03), switch=rj.Switch("time"), rtol=1e-9)
    t_r = push_time + 5.0
    frames = np.r_[0.0, push_time, t_r - 0.1, np.linspace(t_r + 1, T, 6)]
    return synthetic_experiment(truth, sc, frame_times=frames, force_times=np.linspace(0, T, 121),
                                force_noise=0.002, marker_noise=2e-7, seed=seed)


tests = [experiment(5.0, 1), experiment(2.0, 2)]
start = rj.Material(0.25, [2.5e4, 1.3e4], [4e5, 1.5e4], [0.8e5, 6e3])
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    # the simulations inside the fit at rtol 1e-7 (the data were made at 1e-9): ~1e-7 of
    # the force, far below the noise, and half the steps
    joint = fit_fe(tests, init=start, optimizer=optax.lbfgs(), max_iterations=200, rtol=1e-7,
                   labels=["5 s push", "2 s push"])
print(f"L-BFGS: {joint.steps} iterations, {joint.wall_s:.0f} s (compilation included)")


def phys(m):
    return np.r_[m.poisson, m.E, m.force_set, m.deformation_set]


rows = [(n, float(t), float(f), float(s), float((f - t) / s))
        for n, t, f, s in zip(joint.names, phys(truth), phys(joint.material), np.asarray(joint.se))]
table(rows, ["parameter", "truth", "fit", "std. error", "error / s.e."])""")
code("""fig, ax = plt.subplots(1, 2, figsize=(11, 3.6))
ax[0].semilogy(joint.history / joint.history[0])
ax[0].set(xlabel="L-BFGS iteration", ylabel="loss / initial loss", title="loss history (optax L-BFGS)")
for exp, label in zip(tests, ["5 s push", "2 s push"]):
    r = rj.simulate(joint.material, exp.scenario)
    ax[1].plot(exp.t, exp.force, ".", ms=2, color="0.5")
    ax[1].plot(np.asarray(r.ts), np.asarray(r.force), label=f"fit, {label}")
ax[1].set(xlabel="time (s)", ylabel="plate force (N)", title="both tests (data: grey)")
ax[1].legend();""")
md("""The standard errors come from the Gauss–Newton covariance with the noise level estimated per data group;
the estimates lie within a few of them of the truth.

## 2. A two-layer sample

The top half of the sample is softer and less compressible than the bottom half.
`rheojax.mesh.element_groups` labels the elements by their centroids, and `rheojax.Heterogeneous`
assigns one material per group. Heterogeneous bodies run with finite kinematics, whose viscous states
live per element.""")
code("""mesh2 = rj.mesh.rectangle(0.02, 0.01, 6, 4)
groups = rj.mesh.element_groups(mesh2, lambda x: x[:, 1] > 0.005)  # 1: the top layer
layers = [rj.Material(0.3, [4e4], [1.6e5], [4e4]), rj.Material(0.4, [1.5e4], [4.5e4], [1.5e4])]
body = rj.Heterogeneous(layers, groups)
prot = rj.push_hold_release(1e-3, 5.0, 5.0, 20.0)
sc2 = rj.flat_compression(mesh2, prot, body=rj.Body(thickness=0.02, kinematics="finite", volumetric="element"),
                          switch=rj.Switch("time"), rtol=1e-9)
layered = synthetic_experiment(body, sc2, frame_times=[0, 5, 9.9, 10.5, 12, 15, 20],
                               force_times=np.linspace(0, 20, 81), force_noise=0.002, marker_noise=2e-7, seed=3)
init = rj.Heterogeneous([rj.Material(0.33, [2.5e4], [1e5], [2e4])] * 2, groups)
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    two = fit_fe(layered, init, n_branches=1, rtol=1e-7, max_iterations=25)
print(f"Levenberg-Marquardt: {two.steps} iterations, {two.wall_s:.0f} s (compilation included)")
for w in two.warnings:
    print("note:", w)
rows = []
se = dict(zip(two.names, np.asarray(two.se)))
names = ["poisson", "E1", "eta_force1", "eta_deformation1"]
for k, name in enumerate(["bottom", "top"]):
    for n, t, f in zip(names, phys(layers[k]), phys(two.material.group(k))):
        rows.append((f"{n}[{k}] {name}", t, f, float(se[f"{n}[{k}]"])))
table(rows, ["parameter", "truth", "fit", "std. error"])""")
md("""### The recovered field

E1 per element: the truth, the fit, and the fit's standard error relative to the estimate.""")
code("""from matplotlib.tri import Triangulation

tri = Triangulation(*(1e3 * mesh2.nodes.T), mesh2.elements)
E_true = np.asarray(body.per_element().E[:, 0])
E_fit = np.asarray(two.material.per_element().E[:, 0])
rel_se = np.array([se["E1[0]"], se["E1[1]"]])[groups] / E_fit
fig, ax = plt.subplots(1, 3, figsize=(13, 3))
for a, field, title in [(ax[0], E_true / 1e3, "E1 truth (kPa)"), (ax[1], E_fit / 1e3, "E1 fitted (kPa)"),
                        (ax[2], rel_se, "std. error / E1")]:
    pc = a.tripcolor(tri, facecolors=field, edgecolors="w", linewidth=0.3)
    fig.colorbar(pc, ax=a)
    a.set(title=title, aspect="equal", xlabel="x (mm)")
ax[0].set(ylabel="y (mm)");""")
code("""r = rj.simulate(two.material, sc2.replace(ts=layered.markers.times))
u = np.asarray(r.u)
mk = layered.markers
fig, ax = plt.subplots(figsize=(6, 3.5))
for k, t in enumerate(mk.times):
    if t in (0.0, 9.9, 20.0):
        ax.plot(*(1e3 * mk.positions[k]).T, "o", ms=4, mfc="none", label=f"markers, t = {t:g} s")
        draw_mesh(ax, sc2.mesh.nodes * 1e3, sc2.mesh.elements, u[k] * 1e3, color="0.6", ref=False)
ax.set(aspect="equal", xlabel="x (mm)", ylabel="y (mm)", title="fitted body (grey) and the marker data")
ax.legend(fontsize=7, loc="upper right");""")
md("""The force alone cannot tell a soft top from a soft bottom; the marker tracks can. Poisson's ratio,
E1 and the force set of each layer come out within a fraction of a percent; the deformation sets, seen
only through the slow exchange of load between the layers after the release, are the least determined
(standard errors of 20-25 %), and the fit stops at its iteration budget with them still moving along that
flat direction (the note above) — their errors stay inside about 1.5 standard errors. `two.information`
holds each parameter's share of Fisher information per data group; a layer the markers did not sample
would be flagged with a large standard error and an `IdentifiabilityWarning`.""")

nb = nbf.v4.new_notebook(
    cells=cells, metadata={"kernelspec": {"name": "python3", "display_name": "Python 3", "language": "python"}}
)
nbf.write(nb, "identification_pipeline.ipynb")
print("wrote identification_pipeline.ipynb")
