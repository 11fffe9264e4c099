"""Writes fit_experiment.ipynb (kept as code so the notebook stays reviewable)."""

import nbformat as nbf

cells = []
md = lambda s: cells.append(nbf.v4.new_markdown_cell(s))
code = lambda s: cells.append(nbf.v4.new_code_cell(s))

md("""# Fitting a compression experiment: the paper's four-step route vs the FE route

This notebook loads the example experiment in `examples/experiment_clay/` — **synthetic data**:
a rheojax simulation with Table I clay parameters (`truth.json`), recorded with 0.2 % force noise
and 5 µm marker noise — and estimates the parameters twice:

1. the paper's **four-step analytic route** (Poisson's ratio from the held shape, the force set from
   Eq. 5–6, Σc from Eq. 7, the deformation set with Σc fixed), jitted end to end;
2. the **FE route**: Levenberg–Marquardt on the residuals of the full simulation (force curve and every
   marker frame), differentiating through diffrax.

Then it simulates with both results and compares force and shape with the data. The four-step route's
step 3 assumes no switching and a fully relaxed last frame; on data recorded *with* switching that is a
bias, and this is where it shows.""")
code("""import os, warnings
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
import matplotlib.pyplot as plt
import rheojax as rj
from rheojax.io import load_experiment
from rheojax.estimate import estimate_analytic, fit_fe, initial_guess
from rheojax.estimate import compare, format_table, plot_comparison, evaluate

HERE = os.path.abspath("")
EXP = os.path.join(HERE, "..", "examples", "experiment_clay", "experiment.toml")
exp = load_experiment(EXP)
print(exp.note)
print(f"{len(exp.t)} force samples, {len(exp.markers.times)} marker frames, {len(exp.markers.ids)} markers")""")
md("## The data")
code("""fig, ax = plt.subplots(1, 2, figsize=(11, 3.6))
ax[0].plot(exp.t, exp.force, ".", ms=2)
ax[0].set(xlabel="time (s)", ylabel="plate force (N)", xlim=(0, 20), title="force (first 20 s)")
mk = exp.markers
for k, t in enumerate(mk.times):
    label = f"t = {t:.3g} s" if k in (0, 1, len(mk.times) - 1) else None
    ax[1].plot(*(1e3 * mk.positions[k]).T, "o", ms=3, label=label)
ax[1].set(xlabel="x (mm)", ylabel="y (mm)", title="markers: initial, held, recovery track", aspect="equal")
ax[1].legend(fontsize=8);""")
md("""## Both routes

`compare` runs the four-step route (jitted: milliseconds after compilation) and the FE route
(compiles the simulation and its Jacobian first, about a minute), then simulates the experiment with
each result.""")
code("""truth = rj.Material.from_dict(__import__("json").load(open(os.path.join(os.path.dirname(EXP), "truth.json"))))
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    res = compare(exp, truth=truth)
print(format_table(res))
for w in caught:
    print("warning:", w.message)""")
md("""### Which data determine which parameters

Share of each parameter's Fisher information coming from each data group (rows sum to 1), from the FE
route's Jacobian: the held shape fixes Poisson's ratio, the force curve the force set, the recovery track
the deformation set.""")
code("""fe = res["routes"]["fe"]["fit"]
print(f"{'':>18}" + "".join(f"{g:>26}" for g in fe.groups))
for n, row in zip(fe.names, fe.information):
    print(f"{n:>18}" + "".join(f"{x:26.3f}" for x in row))""")
md("""The force is reproduced equally well by both parameter sets (the force-set parameters come from the
same push/hold data). The **shape** is not: the four-step route's deformation set, computed with the
unswitched identity from the last frame, misses the recovery, while the FE route matches the marker track
to the noise level. Parameters the data cannot determine (clay's slow branch relaxes over minutes) are
flagged, with their standard errors, rather than reported as if they were known.""")
code("""plot_comparison(res, exp)""")
md("## Deformed shapes with the fitted parameters, against the markers")
code("""sc = exp.scenario.replace(ts=exp.markers.times)
fig, axes = plt.subplots(1, 3, figsize=(13, 3.4))
routes = [("four-step", res["routes"]["analytic"]["material"]), ("FE route", res["routes"]["fe"]["material"])]
for ax, (label, mat) in zip(axes[1:], routes):
    r = rj.simulate(mat, sc)
    ts = np.asarray(r.ts)
    for t, color in [(9.9, "C0"), (exp.markers.times[-1], "C3")]:
        i = int(np.searchsorted(ts, t, side="right") - 1)
        rj.plot.draw_mesh(ax, sc.mesh.nodes * 1e3, sc.mesh.elements, np.asarray(r.u[i]) * 1e3, color=color, ref=False)
        k = int(np.argmin(np.abs(exp.markers.times - t)))
        ax.plot(*(1e3 * exp.markers.positions[k]).T, "k.", ms=5)
    ax.set_title(f"{label}: held (blue), recovered (red); markers = data")
axes[0].plot(exp.t, exp.force, ".", ms=2, color="0.4", label="data")
for name, r in res["routes"].items():
    axes[0].plot(r["eval"]["t"], r["eval"]["force"], label=name)
axes[0].set(xlim=(0, 20), xlabel="time (s)", ylabel="force (N)")
axes[0].legend();""")

nb = nbf.v4.new_notebook(
    cells=cells, metadata={"kernelspec": {"name": "python3", "display_name": "Python 3", "language": "python"}}
)
nbf.write(nb, "fit_experiment.ipynb")
print("wrote fit_experiment.ipynb")
