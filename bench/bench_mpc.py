"""MPC expert: solve time (median, p95) per control step and closed-loop tracking, per solver.

Every setting flies the same two closed-loop rollouts (a 1 m/s curve with altitude changes
from a perturbed start, and a straight line from hover), 200 control steps each, at N=40 and
N=20. Settings are run round-robin, so load from other processes spreads evenly over them.
Wall-clock times suffer from other processes on a shared machine; `cpu_*` are this
thread's CPU time per command() call (CasADi runs these solvers single-threaded), which is
what the solve costs on an idle core. `tracking_rms_m` is the position error against the time-indexed reference; `deviation_m` is
the largest distance between a setting's trajectory and that of the fully converged
exact-Hessian SQP (the "true" NMPC), which is what a cap on iterations could hurt.
"""

from __future__ import annotations

import time

import numpy as np

from singer.expert.mpc import MPCExpert
from singer.expert.reference import Reference
from singer.sim import frames
from singer.sim.dynamics import step

SETTINGS = {
    # CasADi's own SQP defaults (tol 1e-6, up to 50 iterations): the library-notes baseline.
    "sqp_qrqp_exact": dict(solver="sqpmethod", qp_solver="qrqp", hessian="exact", max_iter=50, tol=1e-6),
    "sqp_qrqp_gn": dict(solver="sqpmethod", qp_solver="qrqp", hessian="gauss-newton", max_iter=50, tol=1e-6),
    "sqp_hpipm_exact": dict(solver="sqpmethod", qp_solver="hpipm", hessian="exact", max_iter=50, tol=1e-6),
    "sqp_hpipm_gn": dict(solver="sqpmethod", qp_solver="hpipm", hessian="gauss-newton", max_iter=50, tol=1e-6),
    "sqp_hpipm_gn_tol1e-4_iter3 (default)": dict(),
    "sqp_hpipm_gn_iter1 (RTI)": dict(solver="sqpmethod", qp_solver="hpipm", hessian="gauss-newton", max_iter=1),
    "ipopt_gn": dict(solver="ipopt", hessian="gauss-newton", tol=1e-6),
    "ipopt_exact": dict(solver="ipopt", hessian="exact", tol=1e-6),
    "fatrop_exact": dict(solver="fatrop", hessian="exact", tol=1e-6),
}
REFERENCE_SETTING = "sqp_qrqp_exact"
# Judged in docs/measurements.md (bench/measurements.py reads this literal).
GOALS = {
    "N=40.sqp_hpipm_gn_tol1e-4_iter3 (default).median_ms":
        ("<=", 3.3, "MPC solve, default solver at N=40, median (ms)"),
}
STEPS = 200


def curve_reference(steps: int = STEPS + 60) -> Reference:
    t = np.arange(steps) / frames.CONTROL_HZ
    radius, speed = 2.0, 1.0
    th = speed / radius * t
    x = np.zeros((steps, 10))
    x[:, 0] = 4.0 + radius * np.sin(th)
    x[:, 1] = 3.0 + radius * np.sin(th) * np.cos(th)
    x[:, 2] = 1.5 + 0.4 * np.sin(0.5 * th)
    x[:, 3:6] = np.gradient(x[:, :3], t, axis=0)
    yaw = np.unwrap(np.arctan2(x[:, 4], x[:, 3]))
    x[:, 6:] = frames.yaw_to_quat(yaw)
    u = np.zeros((steps, 4))
    u[:, 0] = frames.HOVER_THRUST
    u[:, 3] = np.gradient(yaw, t)
    return Reference(t, x, u)


def line_reference(steps: int = STEPS + 60) -> Reference:
    t = np.arange(steps) / frames.CONTROL_HZ
    x = np.tile(frames.hover_state([1.0, 3.0, 1.5]), (steps, 1))
    x[:, 0] += t
    x[:, 3] = 1.0
    u = np.zeros((steps, 4))
    u[:, 0] = frames.HOVER_THRUST
    return Reference(t, x, u)


def _perturbed(state: np.ndarray) -> np.ndarray:
    s = state.copy()
    s[:3] += [0.4, -0.4, 0.3]
    s[3:6] += [-0.4, 0.4, 0.0]
    s[6:] = frames.quat_normalize(s[6:] + [0.0, 0.15, -0.15, 0.2])
    return s


CASES = {
    "curve_perturbed": (curve_reference, lambda ref: _perturbed(ref.x[0])),
    "line_from_hover": (line_reference, lambda ref: frames.hover_state(ref.x[0, :3])),
}


def _rollout(expert: MPCExpert, ref: Reference, start: np.ndarray):
    expert.reset()
    failures = expert.failures
    x = start.copy()
    xs, times, cpu, iters = [x.copy()], [], [], []
    for k in range(STEPS):
        u = expert.command(x, ref, k / frames.CONTROL_HZ)
        times.append(expert.last.solve_s)
        cpu.append(expert.last.solve_cpu_s)
        iters.append(expert.last.iterations)
        x = step(x, u)
        xs.append(x.copy())
    return np.asarray(xs), np.asarray(times), np.asarray(cpu), np.asarray(iters), expert.failures - failures


def main(reps: int = 1, horizons=(40, 20)) -> dict:
    results: dict = {"steps_per_rollout": STEPS, "reps": reps, "cases": list(CASES),
                     "note": "measured on a shared 2-core machine under load from other processes"}
    for n in horizons:
        build_s, experts = {}, {}
        for name, cfg in SETTINGS.items():
            t0 = time.perf_counter()
            experts[name] = MPCExpert(horizon=n, **cfg)
            build_s[name] = time.perf_counter() - t0
        solve = {name: [] for name in SETTINGS}
        solve_cpu = {name: [] for name in SETTINGS}
        iters = {name: [] for name in SETTINGS}
        traj = {name: {} for name in SETTINGS}
        fails = {name: 0 for name in SETTINGS}
        refs = {case: make() for case, (make, _) in CASES.items()}
        for _ in range(reps):
            for case, (_, start_of) in CASES.items():
                ref = refs[case]
                for name in SETTINGS:  # round-robin: every setting sees the same load pattern
                    xs, t, c, it, f = _rollout(experts[name], ref, start_of(ref))
                    solve[name].append(t)
                    solve_cpu[name].append(c)
                    iters[name].append(it)
                    traj[name][case] = xs
                    fails[name] += f
        table = {}
        for name in SETTINGS:
            t = np.concatenate(solve[name]) * 1e3
            c = np.concatenate(solve_cpu[name]) * 1e3
            errs, devs = [], []
            for case in CASES:
                xs = traj[name][case]
                ref_pos = refs[case].x[:STEPS + 1, :3]
                errs.append(np.linalg.norm(xs[40:, :3] - ref_pos[40:], axis=1))
                devs.append(np.max(np.linalg.norm(xs[:, :3] - traj[REFERENCE_SETTING][case][:, :3], axis=1)))
            table[name] = {
                "median_ms": round(float(np.median(t)), 3),
                "p95_ms": round(float(np.percentile(t, 95)), 3),
                "cpu_median_ms": round(float(np.median(c)), 3),
                "cpu_p95_ms": round(float(np.percentile(c, 95)), 3),
                "mean_sqp_iterations": round(float(np.mean(np.concatenate(iters[name]))), 2),
                "tracking_rms_m": round(float(np.sqrt(np.mean(np.concatenate(errs) ** 2))), 4),
                "deviation_m": round(float(max(devs)), 5),
                "failures": int(fails[name]),
                "build_s": round(build_s[name], 3),
            }
        results[f"N={n}"] = table
    return results


if __name__ == "__main__":
    import json
    print(json.dumps(main(), indent=2))
