"""Forward-simulation benchmark (issue: the 2D simulator). Prints one JSON line.

Flat clay sample 30 x 15 mm (30 mm deep), push 5 mm at 1 mm/s, hold 5 s, release,
recover to t = 20 s, time switch at release; meshes of ~100, ~1,000 and ~5,000 nodes;
both modes. For each case (run in its own process, so peak RSS is per case):
forward wall time after JIT (median of several runs), compile time, accepted and
rejected steps, XLA's planned temporary memory and the process peak RSS.

Baseline, in the same process: the same equations (the paper's F_i form) written with
scipy.sparse and ``solve_ivp`` -- RK45 around a sparse LU (``splu`` of K_ff, one solve
per right-hand side) for the quasi-static mode, BDF with the constant sparse Jacobian
for the dynamic mode -- at the same rtol/atol in the same units. Accuracy of both is
measured against a tight-tolerance rheojax run (rtol 1e-10 quasi-static, 1e-9 dynamic)
and reported beside the times.

Usage: python benchmarks/bench_simulate.py [--sizes 12,44,100] [--repeats 5]
       [--baseline-max-nodes 1100]
Set XLA_FLAGS / OPENBLAS_NUM_THREADS to single-threaded for stable numbers (done
below unless already set).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

from _timing import compile_and_time, single_threaded

single_threaded()


def _setup(nx: int, mode: str, rtol: float = 1e-6):
    import rheojax as rj

    mesh = rj.mesh.rectangle(0.03, 0.015, nx, nx // 2)
    prot = rj.push_hold_release(1e-3, 5.0, 5.0, 20.0)
    sc = rj.flat_compression(
        mesh,
        prot,
        body=rj.Body(thickness=0.03, density=1000.0),
        mode=rj.QuasiStatic() if mode == "quasi-static" else rj.Dynamic(),
        rtol=rtol,
    )
    return rj.Material.preset("clay"), sc


# -- scipy baseline -----------------------------------------------------------------------
def _targets_np(traj, col, t):
    """Plate targets (d, d') at the constrained dofs: column 0 is the zero target, the
    plate's trajectory columns follow (the only moving constraint here)."""
    import numpy as np

    vals = np.r_[0.0, np.ravel(traj.position_np(t))]
    slopes = np.r_[0.0, np.ravel(traj.velocity_np(t))]
    return vals[col], slopes[col]


def scipy_baseline(mat, sc, rtol, atol):
    import numpy as np
    import scipy.sparse as sp
    from scipy.integrate import solve_ivp
    from scipy.sparse.linalg import splu

    asm = sc.discretisation.asm
    N = asm.n_dof
    gl, gm = mat.lame(sc.body.plane)
    K = sp.csr_matrix((np.asarray(asm.stiffness(gl, gm)), (asm.rows, asm.cols)), shape=(N, N))
    E = np.asarray(mat.E)
    nb = len(E)
    Et = E.sum()
    psi = sc.options.psi
    plate = sc.constraint("plate")
    traj = plate.trajectory
    top_y = np.asarray(plate.nodes) * 2 + 1
    j_plate = [k.name for k in sc.constraints].index("plate")
    su, sv = sc.schedule.su, sc.sv
    F_out, u_out, t_out = [], [], []
    nfev = 0
    if sc.mode.name == "quasi-static":
        y = np.zeros(N * (1 + nb))  # u, F_1..F_nb
        for seg in sc.schedule.segments:
            cs = seg.cset
            c, f = cs.cdofs, np.flatnonzero(cs.free)
            r = E / np.asarray(mat.viscosity(seg.kappa))
            lu = splu(K[f][:, f].tocsc())
            Kfc = K[f][:, c]
            col = cs.col

            def target(t, col=col):
                return _targets_np(traj, col, t)

            # elastic jump to equilibrium with this free set (c3 = 0)
            u, Fs = y[:N], y[N:].reshape(nb, N)
            delta = np.zeros(N)
            delta[f] = lu.solve(-Fs.sum(0)[f]) / Et
            u = u + delta
            Fs = Fs + E[:, None] * (K @ delta)[None]
            y = np.r_[u, Fs.ravel()]

            def rhs(t, y):
                nonlocal nfev
                nfev += 1
                Fs = y[N:].reshape(nb, N)
                d, dv = target(t)
                v = np.zeros(N)
                v[c] = dv  # exact constraint (CSM would make RK45 stiff at rate psi)
                v[f] = lu.solve((r @ Fs)[f] / Et - Kfc @ v[c])
                Kv = K @ v
                return np.r_[v, (E[:, None] * Kv[None] - r[:, None] * Fs).ravel()]

            scale = np.r_[np.full(N, su), np.full(nb * N, su * Et)]
            teval = seg.ts
            sol = solve_ivp(
                rhs, (seg.t0, seg.t1), y, method="RK45", t_eval=teval, rtol=rtol, atol=atol * scale, dense_output=False
            )
            y = sol.y[:, -1] if len(sol.t) else y
            if seg.t1 not in teval:
                y = solve_ivp(rhs, (teval[-1], seg.t1), y, method="RK45", rtol=rtol, atol=atol * scale).y[:, -1]
            for k in range(len(sol.t)):
                Fs = sol.y[N:, k].reshape(nb, N)
                F_out.append(-Fs.sum(0)[top_y].sum() if j_plate in cs.active else 0.0)
                u_out.append(sol.y[:N, k])
                t_out.append(sol.t[k])
    else:
        m = asm.mass_lumped
        cv = float(mat.c3) + sc.mode.damping * Et
        y = np.zeros(N * (2 + nb))  # u, v, F_1..F_nb
        Id = sp.identity(N, format="csr")
        for seg in sc.schedule.segments:
            cs = seg.cset
            c = cs.cdofs
            fm = cs.free
            r = E / np.asarray(mat.viscosity(seg.kappa))
            Pf = sp.diags(fm / m)
            Pc = sp.diags(1.0 - fm)
            Z = sp.csr_matrix((N, N))
            rows = [
                [Z, Id] + [Z] * nb,
                [-(psi**2) * Pc, -2 * psi * Pc - Pf @ (cv * K)] + [-Pf] * nb,
            ]
            for i in range(nb):
                rows.append([Z, E[i] * K] + [(-r[i] * Id if j == i else Z) for j in range(nb)])
            J = sp.bmat(rows, format="csr")
            col = cs.col

            def forcing(t, col=col, c=c):
                g = np.zeros(J.shape[0])
                d, dv = _targets_np(traj, col, t)
                g[N + c] = 2 * psi * dv + psi**2 * d
                return g

            def rhs(t, y):
                nonlocal nfev
                nfev += 1
                return J @ y + forcing(t)

            scale = np.r_[np.full(N, su), np.full(N, sv), np.full(nb * N, su * Et)]
            teval = seg.ts
            sol = solve_ivp(
                rhs,
                (seg.t0, seg.t1),
                y,
                method="BDF",
                jac=J,
                t_eval=teval,
                rtol=rtol,
                atol=atol * scale,
                first_step=1e-5,
            )
            y = (
                solve_ivp(rhs, (teval[-1], seg.t1), sol.y[:, -1], method="BDF", jac=J, rtol=rtol, atol=atol * scale).y[
                    :, -1
                ]
                if teval[-1] < seg.t1
                else sol.y[:, -1]
            )
            for k in range(len(sol.t)):
                yk = sol.y[:, k]
                a = J @ yk + forcing(sol.t[k])
                u, v, Fs = yk[:N], yk[N : 2 * N], yk[2 * N :].reshape(nb, N)
                lam = m * a[N : 2 * N] + Fs.sum(0) + cv * (K @ v)
                F_out.append(-lam[top_y].sum() if j_plate in cs.active else 0.0)
                u_out.append(u)
                t_out.append(sol.t[k])
    return np.asarray(t_out), np.asarray(F_out), np.asarray(u_out), nfev


def _errors(F, u, ref):
    import numpy as np

    Fr, ur = ref
    return {
        "force_rel_err": float(np.max(np.abs(F - Fr)) / np.max(np.abs(Fr))),
        "shape_err_rel_push": float(np.max(np.abs(u - ur)) / 5e-3),
    }


def run_case(nx: int, mode: str, repeats: int, baseline: bool) -> dict:
    import jax
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    import rheojax as rj

    mat, sc = _setup(nx, mode)
    out = {
        "mode": mode,
        "nodes": sc.mesh.n_nodes,
        "dofs": sc.discretisation.asm.n_dof,
        "band_blocks": [sc.discretisation.layout.nb, sc.discretisation.layout.b],
    }
    tm = compile_and_time(lambda m: rj.simulate(m, sc), mat, repeats)
    res = tm["out"]
    out["compile_s"] = tm["compile_s"]
    if tm["xla_temp_MB"] is not None:
        out["xla_temp_MB"] = tm["xla_temp_MB"]
    out["forward_s_median"] = tm["median_s"]
    out["forward_s_all"] = tm["all_s"]
    out["steps"] = int(res.num_steps)
    out["rejected"] = int(res.num_rejected)
    F = np.asarray(res.force)
    u = np.asarray(res.u).reshape(len(F), -1)
    if baseline:
        _, sc_ref = _setup(nx, mode, rtol=1e-10 if mode == "quasi-static" else 1e-9)
        ref = jax.block_until_ready(rj.simulate(mat, sc_ref))
        ref = (np.asarray(ref.force), np.asarray(ref.u).reshape(len(F), -1))
        out["rheojax_err"] = _errors(F, u, ref)
        # matched accuracy: tighten scipy's tolerances (same factor on rtol and atol)
        # until its force error is within 2x of rheojax's, or the budget is spent
        target = out["rheojax_err"]["force_rel_err"]
        tries = []
        spent = 0.0
        for k in (1.0, 0.1, 0.01, 1e-3, 1e-4):
            t1 = time.perf_counter()
            _, F_b, u_b, nfev = scipy_baseline(mat, sc, sc.options.rtol * k, sc.options.atol * k)
            dt = time.perf_counter() - t1
            spent += dt
            err = _errors(F_b, u_b, ref) if len(F_b) == len(F) else {"force_rel_err": float("nan")}
            tries.append({"tol_factor": k, "s": round(dt, 3), "nfev": int(nfev), **err})
            if err["force_rel_err"] <= 2 * target or spent > 300:
                break
        out["scipy_tries"] = tries
        best = tries[-1]
        out["scipy_s"] = best["s"]
        out["scipy_matched"] = best["force_rel_err"] <= 2 * target
        out["speedup_vs_scipy"] = round(best["s"] / out["forward_s_median"], 1)
    out["peak_rss_MB"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="12,44,100")
    ap.add_argument("--modes", default="quasi-static,dynamic")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--baseline-max-nodes", type=int, default=1100)
    ap.add_argument("--case", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.case:
        nx, mode, base = a.case.split(":")
        print(json.dumps(run_case(int(nx), mode, a.repeats, base == "1")))
        return
    results = []
    for nx in map(int, a.sizes.split(",")):
        nodes = (nx + 1) * (nx // 2 + 1)
        for mode in a.modes.split(","):
            base = "1" if nodes <= a.baseline_max_nodes else "0"
            p = subprocess.run(
                [sys.executable, __file__, "--case", f"{nx}:{mode}:{base}", "--repeats", str(a.repeats)],
                capture_output=True,
                text=True,
            )
            if p.returncode != 0:
                results.append({"nx": nx, "mode": mode, "error": p.stderr[-2000:]})
            else:
                results.append(json.loads(p.stdout.strip().splitlines()[-1]))
    targets = {"quasi_static_1000_nodes_s": 0.020, "dynamic_1000_nodes_s": 2.0}
    print(json.dumps({"benchmark": "simulate_flat_clay", "targets": targets, "cases": results}))


if __name__ == "__main__":
    main()
