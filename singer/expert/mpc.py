"""The MPC expert: nonlinear least-squares tracking of a reference with CasADi.

The problem (FiGS `vehicle_rate_mpc`, weights of the facts file), N shooting intervals of dt:

    min  sum_k |x_k - xr_k|^2_Q + |u_k - ur_k|^2_R  +  |x_N - xr_N|^2_QN
    s.t. x_0 = state,   x_{k+1} = RK4(x_k, u_k, dt),   uf in [0, 1],  |w| <= 5 rad/s

Multiple shooting, variables ordered [u0 x1 u1 x2 ... u_{N-1} xN] with one dynamics "gap"
per interval, so structure-exploiting QP solvers (HPIPM, fatrop) see the OCP layout. The
dynamics are `singer.sim.dynamics.quad_rhs` traced with CasADi symbols: one source of truth
for the simulator and the expert. The measured state x_0, the reference window and the
model's acceleration per unit thrust (mass and thrust factors) are parameters, so the
solver is built once per instance and reused for every rollout and every drone.

The default solver, picked by `bench/bench_mpc.py` (which compares it with exact-Hessian
SQP + qrqp, IPOPT and fatrop), is CasADi's SQP with a Gauss-Newton Hessian (the constant
Hessian of this least-squares cost; the dynamics' curvature is dropped, as acados does),
HPIPM for the structured QPs, tolerance 1e-4, at most 3 SQP iterations per control step,
warm-started from the shifted previous primal and dual solution. Measured at N=40: ~1.4 ms
median CPU time per command (1.4 SQP iterations on average), against ~3.8 ms for
exact-Hessian SQP + qrqp, with closed-loop trajectories within 0.5 mm of the fully
converged exact-Hessian solution.

A failed solve (solver status not success, an exception, a NaN) never raises: the expert
counts it in `failures` and flies the shifted previous plan (hover before any plan).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field as dataclass_field

import casadi as ca
import numpy as np

from singer.expert.reference import Reference
from singer.sim import frames
from singer.sim.dynamics import QuadParams, quad_rhs, saturate, step as sim_step

SOLVERS = ("sqpmethod", "ipopt", "fatrop")
QP_SOLVERS = ("hpipm", "qrqp", "osqp")
HESSIANS = ("gauss-newton", "exact")
# SQP iterations per control step. Warm-started from the shifted plan, most steps converge
# in 1-2; the cap bounds the worst case (bench/bench_mpc.py compares 1, 3 and uncapped).
DEFAULT_SQP_MAX_ITER = 3


@dataclass(frozen=True)
class MPCWeights:
    """Diagonal weights (FiGS `vrmpc_rrt`, as given in the facts file)."""

    position: float = 0.5
    velocity: float = 0.05
    quaternion: float = 0.5
    inputs: tuple[float, float, float, float] = (1.0, 0.1, 0.1, 0.1)
    terminal: float = 0.05          # every state component of x_N
    search: float = 0.05            # reference-search weight (uniform: plain state distance)

    def state_diag(self) -> np.ndarray:
        return np.array([self.position] * 3 + [self.velocity] * 3 + [self.quaternion] * 4)

    def input_diag(self) -> np.ndarray:
        return np.asarray(self.inputs, dtype=np.float64)

    def terminal_diag(self) -> np.ndarray:
        return np.full(frames.STATE_DIM, self.terminal)

    def validate(self):
        values = np.concatenate([self.state_diag(), self.input_diag(), [self.terminal, self.search]])
        if values.shape != (16,) or not np.all(np.isfinite(values)) or np.any(values <= 0):
            raise ValueError(f"MPC weights must be positive and finite (4 input weights), got {self}")


@dataclass
class MPCResult:
    """What one `command` call did (kept on the expert as `last`)."""

    u: np.ndarray
    ok: bool
    status: str
    iterations: int
    solve_s: float              # wall time of the whole command() call
    solve_cpu_s: float          # CPU time of this thread (robust to other processes' load)
    reference_index: int


def _rk4_function(dt: float, substeps: int) -> ca.Function:
    """x_next = RK4(x, u, accel_per_thrust): the model's mass/thrust enter as one parameter."""
    x = ca.SX.sym("x", frames.STATE_DIM)
    u = ca.SX.sym("u", frames.INPUT_DIM)
    k_a = ca.SX.sym("accel_per_thrust")

    def rhs(xs):
        return ca.vertcat(*quad_rhs(*[xs[i] for i in range(10)], *[u[i] for i in range(4)], k_a, frames.GRAVITY))

    h = dt / substeps
    xn = x
    for _ in range(substeps):
        k1 = rhs(xn)
        k2 = rhs(xn + 0.5 * h * k1)
        k3 = rhs(xn + 0.5 * h * k2)
        k4 = rhs(xn + h * k3)
        xn = xn + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("rk4", [x, u, k_a], [xn])


class MPCExpert:
    """Tracks a `Reference` with a receding-horizon NMPC; `command(state, reference, t) -> u`.

    params: the model's nominal mass/thrust (override per call with `command(..., params=)`).
    horizon, dt: N shooting intervals of dt seconds (the reference must be sampled at dt).
    solver: "sqpmethod" (with `qp_solver` hpipm | qrqp | osqp), "ipopt" or "fatrop".
    hessian: "gauss-newton" (default) or "exact" (fatrop supports only "exact").
    max_iter: iteration cap (None: 3 SQP iterations, or 100 for ipopt/fatrop).
    search_window: the reference sample tracked is the closest within +-search_window
    samples of the time index (0: plain time indexing).
    """

    def __init__(self, params: QuadParams = QuadParams(), horizon: int = 40, dt: float = 0.05,
                 weights: MPCWeights = MPCWeights(), solver: str = "sqpmethod", warm_start: bool = True,
                 *, qp_solver: str = "hpipm", hessian: str | None = None, max_iter: int | None = None,
                 search_window: int = 4, substeps: int = 1, tol: float = 1e-4, hpipm_mode: str = "speed"):
        if solver not in SOLVERS:
            raise ValueError(f"unknown MPC solver {solver!r}; choose one of {SOLVERS}")
        if qp_solver not in QP_SOLVERS:
            raise ValueError(f"unknown QP solver {qp_solver!r}; choose one of {QP_SOLVERS}")
        if hessian is None:
            # CasADi's fatrop interface takes no user Hessian; the others get Gauss-Newton.
            hessian = "exact" if solver == "fatrop" else "gauss-newton"
        if solver == "fatrop" and hessian != "exact":
            raise ValueError("CasADi's fatrop interface accepts no custom (Gauss-Newton) Hessian; use hessian='exact'")
        if hessian not in HESSIANS:
            raise ValueError(f"unknown Hessian {hessian!r}; choose one of {HESSIANS}")
        if int(horizon) < 1:
            raise ValueError(f"MPC horizon must be >= 1, got {horizon}")
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"MPC dt must be positive, got {dt}")
        if max_iter is not None and int(max_iter) < 1:
            raise ValueError(f"max_iter must be >= 1 or None, got {max_iter}")
        weights.validate()
        self.params = params
        self.horizon = int(horizon)
        self.dt = float(dt)
        self.weights = weights
        self.solver_name = solver
        self.qp_solver = qp_solver
        self.hessian = hessian
        self.max_iter = None if max_iter is None else int(max_iter)
        self.warm_start = bool(warm_start)
        self.search_window = int(search_window)
        self.substeps = int(substeps)
        self.tol = float(tol)
        self.hpipm_mode = hpipm_mode
        self.failures = 0
        self.solves = 0
        self.last: MPCResult | None = None
        self._build()
        self.reset()

    # ------------------------------------------------------------------ construction
    def _build(self):
        n, nx, nu = self.horizon, frames.STATE_DIM, frames.INPUT_DIM
        f = _rk4_function(self.dt, self.substeps)
        stage = nu + nx                     # one stage of w: [u_k, x_{k+1}]
        self._stage = stage
        self._nw = n * stage
        self._ng = n * nx
        w = ca.SX.sym("w", self._nw)
        x0 = ca.SX.sym("x0", nx)
        xr = ca.SX.sym("xr", nx, n + 1)
        ur = ca.SX.sym("ur", nu, n)
        k_a = ca.SX.sym("accel_per_thrust")
        q = self.weights.state_diag()
        r = self.weights.input_diag()
        qn = self.weights.terminal_diag()

        us = [w[k * stage:k * stage + nu] for k in range(n)]
        xs = [x0] + [w[k * stage + nu:(k + 1) * stage] for k in range(n)]
        cost = 0  # the x_0 term is a constant (x_0 is the measured state) and is left out
        gaps = []
        for k in range(n):
            eu = us[k] - ur[:, k]
            cost += ca.dot(r * eu, eu)
            ex = xs[k + 1] - xr[:, k + 1]
            cost += ca.dot((qn if k + 1 == n else q) * ex, ex)
            # HPIPM wants the gap as [A B -I], fatrop as x_{k+1} - F: same constraint, sign flipped.
            if self.solver_name == "fatrop":
                gaps.append(xs[k + 1] - f(xs[k], us[k], k_a))
            else:
                gaps.append(f(xs[k], us[k], k_a) - xs[k + 1])
        p = ca.vertcat(k_a, x0, ca.vec(xr), ca.vec(ur))
        nlp = {"x": w, "p": p, "f": cost, "g": ca.vertcat(*gaps)}
        # OCP layout for the structure-exploiting solvers: stage 0 has no state variable.
        layout = {"N": n, "nx": [0] + [nx] * n, "nu": [nu] * n + [0], "ng": [0] * (n + 1)}

        opts = {"print_time": False, "error_on_fail": False}
        if self.solver_name == "sqpmethod":
            qp_opts = {"error_on_fail": False}
            if self.qp_solver == "qrqp":
                qp_opts.update({"print_iter": False, "print_header": False, "print_info": False})
            elif self.qp_solver == "hpipm":
                qp_opts.update(layout)
                qp_opts["hpipm"] = {"iter_max": 50, "mode": self.hpipm_mode, "warm_start": 0}
            elif self.qp_solver == "osqp":
                qp_opts.update({"osqp": {"verbose": False, "eps_abs": 1e-6, "eps_rel": 1e-6},
                                "warm_start_primal": True})
            opts.update({
                "qpsol": self.qp_solver, "qpsol_options": qp_opts,
                "print_header": False, "print_iteration": False, "print_status": False,
                "max_iter": self.max_iter if self.max_iter is not None else DEFAULT_SQP_MAX_ITER,
                "tol_pr": self.tol, "tol_du": self.tol,
            })
        elif self.solver_name == "ipopt":
            ipopt = {"print_level": 0, "sb": "yes", "tol": self.tol, "max_iter": self.max_iter or 100}
            if self.warm_start:
                ipopt.update({"warm_start_init_point": "yes", "warm_start_bound_push": 1e-6,
                              "warm_start_mult_bound_push": 1e-6, "mu_init": 1e-3})
            opts["ipopt"] = ipopt
        elif self.solver_name == "fatrop":
            opts.update(layout)
            opts.update({"structure_detection": "manual", "expand": True,
                         "fatrop": {"print_level": 0, "max_iter": self.max_iter or 100, "tol": self.tol,
                                    "mu_init": 1e-2 if self.warm_start else 1e-1}})
        if self.hessian == "gauss-newton":
            # The Gauss-Newton Hessian of this least-squares cost is its constant weight
            # diagonal (times 2): the dynamics' second derivatives are dropped, as in acados.
            hess_diag = np.tile(np.concatenate([r, q]), n) * 2.0
            hess_diag[-nx:] = 2.0 * qn
            lam_f = ca.SX.sym("lam_f")
            lam_g = ca.SX.sym("lam_g", self._ng)
            hess = ca.SX(ca.diag(ca.DM(hess_diag))) * lam_f
            opts["hess_lag"] = ca.Function("nlp_hess_l", [w, p, lam_f, lam_g], [ca.triu(hess)],
                                           ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"])
        self._solver = ca.nlpsol("mpc", self.solver_name, nlp, opts)

        lbw = np.full(self._nw, -np.inf)
        ubw = np.full(self._nw, np.inf)
        for k in range(n):
            base = k * stage
            lbw[base] = frames.THRUST_BOUNDS[0]
            ubw[base] = frames.THRUST_BOUNDS[1]
            lbw[base + 1:base + nu] = -frames.RATE_BOUND
            ubw[base + 1:base + nu] = frames.RATE_BOUND
        # Converting numpy to CasADi costs ~0.1 us per number, so everything that does not
        # change between solves is converted once, and the warm start stays in CasADi form.
        self._lbw = ca.DM(lbw)
        self._ubw = ca.DM(ubw)
        self._u_low = lbw[:nu].copy()
        # The shift as a CasADi function: ~10x cheaper than slicing DMs from Python.
        w_prev = ca.SX.sym("w", self._nw)
        lam_w_prev = ca.SX.sym("lam_w", self._nw)
        lam_g_prev = ca.SX.sym("lam_g", self._ng)
        self._shift_fn = ca.Function("shift", [w_prev, lam_w_prev, lam_g_prev], [
            ca.vertcat(w_prev[stage:], w_prev[-stage:]),
            ca.vertcat(lam_w_prev[stage:], lam_w_prev[-stage:]),
            ca.vertcat(lam_g_prev[nx:], lam_g_prev[-nx:]),
        ])
        self._u_high = ubw[:nu].copy()

    # ------------------------------------------------------------------ warm start
    def reset(self):
        """Forget the warm start (call between rollouts)."""
        self._w = None
        self._lam_w = None
        self._lam_g = None

    def warm_state(self):
        """The warm start to carry to the next solve (None before the first); with
        `set_warm_state`, one solver serves several episodes in lockstep."""
        return None if self._w is None else (self._w, self._lam_w, self._lam_g)

    def set_warm_state(self, warm) -> None:
        if warm is None:
            self.reset()
        else:
            self._w, self._lam_w, self._lam_g = warm

    def _shift(self):
        """Advance the stored solution by one interval, repeating the last stage."""
        self._w, self._lam_w, self._lam_g = self._shift_fn(self._w, self._lam_w, self._lam_g)

    def plan(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The current plan, predicted states x_1..x_N (N, 10) and inputs u_0..u_{N-1} (N, 4),
        or None before the first solve (after a failed solve: the shifted previous plan)."""
        if self._w is None:
            return None
        body = self._w.full().reshape(self.horizon, self._stage)
        return body[:, frames.INPUT_DIM:].copy(), body[:, :frames.INPUT_DIM].copy()

    # ------------------------------------------------------------------ reference
    def reference_window(self, state: np.ndarray, reference: Reference, t: float,
                         params: QuadParams | None = None):
        """Reference states (N+1, 10), inputs (N, 4) and the index of the matched sample.

        The reference input is the model's hover thrust (not the reference's thrust column:
        it depends on the mass/thrust the expert believes) and the reference body rates."""
        count = len(reference)
        if count < 1:
            raise ValueError("empty reference")
        if count > 1:
            ref_dt = float(reference.t[1] - reference.t[0])
            if abs(ref_dt - self.dt) > 1e-6:
                raise ValueError(f"reference sampled every {ref_dt:.4f} s but the MPC steps {self.dt:.4f} s; "
                                 "resample the reference at the MPC rate")
        k0 = int(np.clip(np.rint((t - reference.t[0]) / self.dt), 0, count - 1))
        lo, hi = max(0, k0 - self.search_window), min(count, k0 + self.search_window + 1)
        candidates = reference.x[lo:hi]
        aligned_q = np.where((candidates[:, 6:] @ state[6:] < 0)[:, None], -candidates[:, 6:], candidates[:, 6:])
        diff = np.concatenate([candidates[:, :6] - state[:6], aligned_q - state[6:]], axis=1)
        j = lo + int(np.argmin(self.weights.search * np.einsum("ij,ij->i", diff, diff)))
        idx = np.minimum(np.arange(j, j + self.horizon + 1), count - 1)
        xr = reference.x[idx].copy()
        # Sign-align quaternions (q and -q are one attitude, the cost must not see a jump):
        # the first to the current attitude, then each to its predecessor.
        quats = xr[:, 6:]
        flips = np.empty(quats.shape[0])
        flips[0] = quats[0] @ state[6:]
        flips[1:] = np.einsum("ij,ij->i", quats[1:], quats[:-1])
        xr[:, 6:] *= np.cumprod(np.where(flips < 0, -1.0, 1.0))[:, None]
        ur = np.empty((self.horizon, frames.INPUT_DIM))
        ur[:, 0] = (self.params if params is None else params).hover_thrust
        ur[:, 1:] = reference.u[idx[:-1], 1:]
        return xr, ur, j

    # ------------------------------------------------------------------ control
    def command(self, state, reference: Reference, t: float, params: QuadParams | None = None) -> np.ndarray:
        """The first input of the optimal plan; on a failed solve the shifted previous plan's.

        params: the mass/thrust the model assumes for this solve (default: the expert's own
        `params`); the solver is the same, only a parameter changes."""
        state = np.asarray(state, dtype=np.float64)
        if state.shape != (frames.STATE_DIM,):
            raise ValueError(f"MPC state must have shape (10,), got {state.shape}")
        self.solves += 1
        start = (time.perf_counter(), time.thread_time())
        model = self.params if params is None else params
        if not np.all(np.isfinite(state)):
            return self._fallback(start, "non-finite state", 0, -1, model)
        xr, ur, j = self.reference_window(state, reference, t, model)
        p = np.concatenate([[model.accel_per_thrust], state, xr.ravel(), ur.ravel()])
        if self.warm_start and self._w is not None:
            self._shift()
            w0, lam_w0, lam_g0 = self._w, self._lam_w, self._lam_g
        else:
            w0 = np.concatenate([ur, xr[1:]], axis=1).ravel()
            lam_w0, lam_g0 = 0, 0
        try:
            sol = self._solver(x0=w0, p=p, lbx=self._lbw, ubx=self._ubw, lbg=0, ubg=0,
                               lam_x0=lam_w0, lam_g0=lam_g0)
            stats = self._solver.stats()
        except RuntimeError as err:
            return self._fallback(start, f"solver error: {err}", 0, j, model)
        w = sol["x"]
        status = str(stats.get("return_status", ""))
        iterations = int(stats.get("iter_count", 0))
        # A capped SQP (real-time iterations) returns its last iterate by design: usable.
        ok = bool(stats.get("success", False)) or (
            self.solver_name == "sqpmethod" and status.lower() == "maximum_iterations_exceeded")
        if not ok or not w.is_regular():
            return self._fallback(start, status or "non-finite solution", iterations, j, model)
        self._w, self._lam_w, self._lam_g = w, sol["lam_x"], sol["lam_g"]
        u = np.clip(w[:frames.INPUT_DIM].full().ravel(), self._u_low, self._u_high)
        self.last = MPCResult(u=u, ok=True, status=status, iterations=iterations,
                              solve_s=time.perf_counter() - start[0],
                              solve_cpu_s=time.thread_time() - start[1], reference_index=j)
        return u.copy()

    def _fallback(self, start: tuple[float, float], status: str, iterations: int, j: int,
                  model: QuadParams) -> np.ndarray:
        """Count the failure and fly the previous plan one interval on (hover without one)."""
        self.failures += 1
        if self._w is not None:
            self._shift()
            u = np.clip(self._w[:frames.INPUT_DIM].full().ravel(), self._u_low, self._u_high)
        else:
            u = np.array([model.hover_thrust, 0.0, 0.0, 0.0])
        self.last = MPCResult(u=u, ok=False, status=status, iterations=iterations,
                              solve_s=time.perf_counter() - start[0],
                              solve_cpu_s=time.thread_time() - start[1], reference_index=j)
        return u.copy()


_EXPERTS: dict[tuple, MPCExpert] = {}


def get_expert(**kwargs) -> MPCExpert:
    """One MPCExpert per process and configuration: building the solver costs ~0.1-0.5 s."""
    key = tuple(sorted((k, repr(v)) for k, v in kwargs.items()))
    expert = _EXPERTS.get(key)
    if expert is None:
        expert = MPCExpert(**kwargs)
        _EXPERTS[key] = expert
    expert.reset()
    return expert


@dataclass
class Rollout:
    states: np.ndarray          # (T+1, 10) plant states, the start included
    commands: np.ndarray        # (T, 4) commands applied (after saturation)
    times: np.ndarray           # (T+1,) s
    collided: bool
    solve_failures: int
    reference_indices: np.ndarray = dataclass_field(default_factory=lambda: np.zeros(0, dtype=np.int64))


def track(reference: Reference, start_state, params_true: QuadParams = QuadParams(), *,
          expert: MPCExpert, field=None, max_steps: int | None = None,
          rng: np.random.Generator | None = None, model_noise_std: float = 0.0,
          collision_radius: float = 0.15, expert_params: QuadParams | None = None) -> Rollout:
    """Fly `reference` from `start_state` with the MPC in closed loop on the simulator.

    The plant uses `params_true`. The expert's model uses `expert_params`, by default the
    expert's own (nominal) params, so a randomized plant is flown by an expert that does
    not know its mass and thrust (as in SOUS VIDE); pass `expert_params=params_true` for
    a privileged expert that does. Runs len(reference) control steps unless max_steps
    says otherwise, and stops at the first collision when a distance field is given.
    """
    x = np.asarray(start_state, dtype=np.float64).copy()
    if x.shape != (frames.STATE_DIM,) or not np.all(np.isfinite(x)):
        raise ValueError(f"start state must be 10 finite numbers, got {start_state!r}")
    steps = len(reference) if max_steps is None else int(max_steps)
    if steps < 0:
        raise ValueError(f"max_steps must be >= 0, got {max_steps}")
    expert.reset()
    failures_before = expert.failures
    states = [x.copy()]
    commands = []
    indices = []
    collided = False
    control_dt = 1.0 / frames.CONTROL_HZ
    for k in range(steps):
        t = k * control_dt
        u = saturate(expert.command(x, reference, t, expert_params))
        indices.append(expert.last.reference_index)
        x = sim_step(x, u, params_true, model_noise_std=model_noise_std, rng=rng)
        commands.append(u)
        states.append(x.copy())
        if field is not None and field.collides(x[:3], radius=collision_radius):
            collided = True
            break
    states_arr = np.asarray(states)
    return Rollout(
        states=states_arr,
        commands=np.asarray(commands).reshape(-1, frames.INPUT_DIM),
        times=np.arange(states_arr.shape[0]) * control_dt,
        collided=collided,
        solve_failures=expert.failures - failures_before,
        reference_indices=np.asarray(indices, dtype=np.int64),
    )
