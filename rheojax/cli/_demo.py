"""``rheojax demo``: finite-strain simulations of a clay sample in both modes against
the paper's small-strain closed form, the choice of a test that determines every
parameter, and a fit of a synthetic experiment of it by both estimation routes.

The simulations push the paper's 5 mm, a third of the height: far beyond the ~10 % of
strain up to which small strain holds, so finite kinematics is the right model there.
The fit's tests push 1 mm (:data:`DEMO_FIT_SPEED`), where small strain is the right
model: there the analytic route, a small-strain model by construction, and the FE route
fit the same body."""

from __future__ import annotations

import time


def cmd_demo(args) -> int:
    """Flat clay sample: simulate at finite strain (quasi-static and dynamic), compare with
    Eq. 5-6; then fit a synthetic experiment of a gentle test with both estimation routes."""
    import jax
    import numpy as np

    from ..estimate import geometry_factor, push_hold_force
    from ..io import RunFolder, write_force_csv, write_result_npz
    from ..mesh import rectangle
    from ..plot import plot_force
    from ..sim import Body, Material, flat_compression, push_hold_release, simulate
    from ..sim._modes import mode_from_name

    folder = RunFolder(args.out, "rheojax demo", overwrite=args.overwrite)
    out = folder.path
    mat = Material.preset("clay")
    mesh = rectangle(0.03, 0.015, 12, 6)
    prot = push_hold_release(1e-3, 5.0, 5.0, 20.0)
    body = Body(thickness=0.03, density=1000.0)
    squeezed = Body(thickness=0.03, density=1000.0, kinematics="finite")
    curves = {}
    for mode in ("quasi-static", "dynamic"):
        sc = flat_compression(mesh, prot, body=squeezed, mode=mode_from_name(mode))
        t0 = time.perf_counter()
        res = jax.block_until_ready(simulate(mat, sc))
        print(f"{mode:>12}: {int(res.num_steps)} steps, {time.perf_counter() - t0:.2f} s (incl. compile)")
        tag = mode.replace("-", "_")
        write_force_csv(folder.file(f"force_{tag}.csv"), res.ts, res.force)
        write_result_npz(folder.file(f"result_{tag}.npz"), res)
        res.plot(
            folder.file(f"simulation_{tag}.png"), times=[0.0, 5.0, 10.0, 20.0], title=f"clay, {mode}, finite strain"
        )
        curves[f"FE {mode}, finite strain"] = (np.asarray(res.ts), np.asarray(res.force))
    G = geometry_factor(sc, mat.poisson).G
    t = np.linspace(0, 10, 201)[:-1]
    closed = np.asarray(push_hold_force(mat, G, 1e-3, 5.0, t))
    curves["Eq. 5-6 (analytic, small strain)"] = (t, closed)
    plot_force(curves, folder.file("force_vs_analytic.png"), title="clay: FE at finite strain vs the paper's force")
    peak = float(np.max(res.force))
    print(
        f"peak force: {peak:.4g} N at finite strain, {closed.max():.4g} N by the paper's small-strain closed form "
        f"({100 * (peak / closed.max() - 1):+.0f} %): Table I's parameters were identified with the small-strain "
        "model, so at a third of the height they describe the paper's clay only through it; fit with "
        '[body] kinematics = "finite" to describe it there'
    )

    # a fit: first choose the test (the FE route's Fisher information at a clay prior,
    # with the noise the data will have), then fit a synthetic experiment of it
    from ..estimate import choose_protocol, compare, format_table, plot_comparison, predicted_errors
    from ..plot import plot_design

    force_noise, marker_noise = 0.002, 5e-6
    print(
        f"designing the fit's test: which push-hold-recovery test ({1e3 * 5 * DEMO_FIT_SPEED:g} mm in 5 s, where "
        "small strain is the right model) determines every parameter? "
        "(FE route's Fisher information, clay prior, force noise 0.2 % of peak, markers 5 µm) ..."
    )
    coarse = rectangle(0.03, 0.015, 6, 3)  # the information hardly depends on the mesh
    designs = []
    for hold, end in DEMO_TESTS:
        test = _demo_test(mat, coarse, body, hold, end)
        label = f"hold {hold:g} s, record {end:g} s"
        designs.append(predicted_errors(mat, test, label=label, force_noise=force_noise, marker_noise=marker_noise))
        name, worst = designs[-1].worst
        print(f"  {label:>28}: least determined {name} ± {100 * worst:.3g} %")
    k = choose_protocol(designs, target=DEMO_TARGET)
    chosen = designs[k]
    lesson = "\n".join(d.table() for d in designs)
    folder.file("design.txt").write_text(lesson + "\n")
    plot_design(designs, folder.file("design.png"), target=DEMO_TARGET, chosen=k)
    print(f"chosen: {chosen.label} (every parameter within ± {100 * DEMO_TARGET:g} %)")
    short = designs[0]
    name, worst = short.worst
    print(
        f"lesson: the short test ({short.label}) cannot determine {name} (± {100 * worst:.3g} %): the slow "
        f"branch relaxes over minutes; see design.txt / design.png"
    )
    hold, end = DEMO_TESTS[k]
    print(f"fit: synthetic clay experiment of the chosen test ({chosen.label}), both routes ...")
    exp = _demo_test(mat, mesh, body, hold, end, force_noise=force_noise, marker_noise=marker_noise)
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = compare(exp, truth=mat)
    table = format_table(res)
    print(table)
    for w in caught:
        print(f"warning: {w.message}")
    (folder.file("fit_comparison.txt")).write_text(table + "\n")
    plot_comparison(res, exp, folder.file("fit_comparison.png"))
    folder.finish()
    print(f"wrote plots and data to {out}/")
    return 0


DEMO_TESTS = ((5.0, 20.0), (5.0, 120.0), (300.0, 900.0))
"""The demo's candidate tests (hold, record length in s; a 5 s push at
:data:`DEMO_FIT_SPEED`), shortest first."""
DEMO_FIT_SPEED = 2e-4
"""The push speed of the fit's tests (m/s): 1 mm in 5 s, a fifteenth of the height, so
that the run's principal strain stays below ``SMALL_STRAIN_LIMIT`` and small strain is
the right model for both estimation routes."""
DEMO_TARGET = 0.1
"""The demo's test must determine every parameter to this relative standard error."""


def _demo_test(mat, mesh, body, hold: float, end: float, *, force_noise: float = 0.0, marker_noise: float = 0.0):
    """A synthetic push (5 s at :data:`DEMO_FIT_SPEED`) - hold - recovery experiment of the
    demo: force samples dense while pushed, a held frame and a recovery track of camera
    frames."""
    import numpy as np

    from ..estimate import synthetic_experiment
    from ..sim import flat_compression, push_hold_release

    t_r = 5.0 + hold
    prot = push_hold_release(DEMO_FIT_SPEED, 5.0, hold, end)
    sc = flat_compression(mesh, prot, body=body)
    frames = np.r_[0.0, t_r - 0.1, t_r + np.geomspace(0.2, end - t_r, 10)]
    ft = np.unique(np.r_[np.linspace(0, t_r, 401), np.linspace(t_r, end, 101)])
    return synthetic_experiment(
        mat,
        sc.replace(rtol=1e-10),
        frame_times=frames,
        force_times=ft,
        force_noise=force_noise,
        marker_noise=marker_noise,
        seed=1,
    )
