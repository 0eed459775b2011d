#!/usr/bin/env python3
"""freepush's MPC solver against CasADi + IPOPT on the same OCP.

What it is for
--------------
The warm MPC step of freepush (server/src/ocp.rs solved by Debian's Ipopt
through ffi/) is compared with CasADi's ``nlpsol('ipopt')`` on the *same*
optimal control problem, solved from the *same* sequence of initial states:

* The OCP is the pose-goal problem of server/src/ocp.rs in the default free
  mode with the terminal cost only (``mpc.routes = false``): multiple
  shooting with RK4, decision vector ``[u0, x1, u1, x2, ..., u(N-1), xN]``,
  the measured ``x0`` and the goal as parameters, the GCM contact dynamics of
  server/model/src/dynamics.rs (tanh floor friction), the same cost,
  bounds and constraint rows, exact Hessian. Every number (horizon, dt,
  substeps, q, r, stage weight, limits, box and robot) is read from
  ``freepush-server config`` for the bench configuration, so nothing is
  copied by hand. The Ipopt options are those of
  ``server/src/controller.rs::ipopt_options`` and ``ffi/src/options.rs``.
* The states come from our own closed-loop bench: for every scenario and
  round, ``freepush-server bench --plant model --rows nominal --trace``
  runs our controller (no iteration budgets, no deadline cut, so every
  solve runs to ``tol``), and the trace's ``state`` of each step (what the
  controller planned from) is replayed into CasADi. CasADi is warm-started
  the way our controller warm-starts (controller.rs ``shift_solution``):
  its own previous primal and multipliers (``lam_x0``, ``lam_g0``) shifted
  by one interval, the last control repeated and the last state rolled
  forward, with ``warm_start_init_point yes`` and ``mu_init 1e-6``. The
  first step of a run is cold for both (our rollout guess, replicated
  here) and is reported apart.
* Timing: ours is the trace's ``solve_ms`` (wall time of the Ipopt call,
  callbacks included); CasADi's is ``time.perf_counter`` around the solver
  call (Python marshalling included) and CasADi's own ``t_wall_total``.
* Equality of the OCPs is checked three ways: (1) at every step, CasADi's
  first command against the one our controller sent; (2) at a few steps,
  our ``freepush-server plan`` solution evaluated in CasADi's NLP (its
  objective against our reported cost, and CasADi's dynamics gaps at our
  plan); (3) at the same steps CasADi solved cold from the same rollout
  guess as ours, its converged objective and first command against ours.

By default CasADi evaluates its functions (objective, constraints, their
exact derivatives) with its SX virtual machine, the usual way to call
``nlpsol``. ``--codegen DIR`` evaluates them instead from their generated C
code, compiled once with gcc into a shared library (a faster CasADi, at
about ten minutes of compilation).

Rounds alternate ours, CasADi, ours, CasADi ... and ``uptime`` is recorded
before and after every phase. Each phase holds the CPU lock
(``flock(2)`` on ``--lock``, the file ``flock(1)`` uses) so it never
overlaps other benchmarks; do not wrap this script in ``flock`` yourself
(it would wait for itself), or pass ``--lock ''`` if you do.

How to run
----------
See README.md beside this file. In short::

    python3 -m venv target/casadi-venv
    target/casadi-venv/bin/pip install casadi numpy
    cp target/release/freepush-server /tmp/fps-casadi-bin
    target/casadi-venv/bin/python server/benches/casadi/compare.py \\
        --bin /tmp/fps-casadi-bin --scenario left30_1.5m --rounds 2

It prints a table and writes every figure to ``--out`` (JSON).
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import fcntl
import hashlib
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# One BLAS thread: our Ipopt links the reference BLAS (single-threaded), and
# the machine has two cores shared with other work.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import casadi as ca  # noqa: E402
import numpy as np  # noqa: E402

NX, NU = 9, 2
BLOCK = NX + NU
# State layout (server/model/src/state.rs).
IX_X, IX_Y, IX_THETA, IX_V, IX_OMEGA, IX_PHI, IX_D, IX_PHI_DOT, IX_D_DOT = range(NX)
GRAVITY = 9.81  # server/model/src/params.rs
INF = math.inf

# The bench configuration of the comparison: the paper's terminal cost only
# (no route), and every solve run to convergence (no iteration budgets, no
# deadline cut), so that both solvers stop at the same tolerance.
BENCH_CONFIG = {
    "mpc": {
        "routes": False,
        "warm_iterations": 0,
        "cold_iterations": 0,
        "deadline_ms": 10000,
    }
}

# Ipopt options our solver sets that are not in the configuration
# (ffi/src/options.rs defaults and controller.rs `ipopt_options`).
WARM_START_BOUND_PUSH = 1e-6  # also _bound_frac, _slack_bound_push, _slack_bound_frac
WARM_START_MULT_BOUND_PUSH = 1e-6
MU_INIT_COLD = 0.1
MU_INIT_WARM = 1e-6
ACCEPTABLE_ITER = 5
ACCEPTABLE_TOL_FACTOR = 100.0  # acceptable_tol = 100 tol
MUMPS_OPTIONS = {
    "mumps_permuting_scaling": 0,
    "mumps_scaling": 0,
    "mumps_pivot_order": 0,
}

# controller.rs: a plan that moves the box less than STUCK_MOTION while it is
# farther than STUCK_DISTANCE from the goal is "stuck" (the next guess is tried).
STUCK_MOTION = 0.02
STUCK_DISTANCE = 0.05


def u_index(k: int) -> int:
    return BLOCK * k


def x_index(k: int) -> int:
    assert k >= 1
    return BLOCK * (k - 1) + NU


def wrap_angle(a: float) -> float:
    w = math.fmod(a, 2 * math.pi)
    if w < 0:
        w += 2 * math.pi
    return w - 2 * math.pi if w > math.pi else w


# --------------------------------------------------------------------------
# Scenarios (server/src/sim.rs `Scenario::reference`, `Scenario::sideways`):
# a goal `distance` from the box's start pose at `bearing` in its frame,
# robot at the origin facing +x, contact offset d, φ = 0; heading 0.


def scenario_goal_spec(name: str) -> tuple[float, float]:
    """(distance m, bearing deg) of a pose-goal scenario, from its name."""
    if m := re.fullmatch(r"(left|right)(\d+)_(\d+(?:\.\d+)?)m", name):
        sign = 1.0 if m.group(1) == "left" else -1.0
        return float(m.group(3)), sign * float(m.group(2))
    if m := re.fullmatch(r"(?:offset_d[\d.]+_)?straight_(\d+(?:\.\d+)?)m", name):
        return float(m.group(1)), 0.0
    if m := re.fullmatch(r"sideways_(\d+(?:\.\d+)?)m_(left|right)", name):
        return float(m.group(1)), 90.0 if m.group(2) == "left" else -90.0
    if m := re.fullmatch(r"behind_(\d+(?:\.\d+)?)m", name):
        return float(m.group(1)), 180.0
    raise SystemExit(f"{name}: not a pose-goal scenario this script knows (paths are not supported)")


# --------------------------------------------------------------------------
# The model (server/model/src/dynamics.rs, integrate.rs), written for CasADi
# SX with the same operations in the same order.


class PushModel:
    def __init__(self, cfg: dict):
        robot, obj = cfg["robot"], cfg["object"]
        self.depth, self.width = obj["depth"], obj["width"]
        self.mass = obj["mass"]
        self.inertia = (
            obj["inertia"]
            if obj["inertia"] is not None
            else self.mass * (self.depth**2 + self.width**2) / 12.0
        )
        self.s = self.depth / 2.0 + robot["radius"]
        self.corner_friction = obj["mu"] * self.mass * GRAVITY / 4.0
        self.steep = obj["friction_steepness"]
        self.friction_model = obj["friction_model"]
        if self.friction_model not in ("tanh", "isotropic"):
            raise SystemExit(f"unknown friction model {self.friction_model}")

    def object_pose(self, x):
        psi = x[IX_THETA] + x[IX_PHI]
        d = x[IX_D]
        return [
            x[IX_X] + ca.cos(psi) * self.s + ca.sin(psi) * d,
            x[IX_Y] + ca.sin(psi) * self.s - ca.cos(psi) * d,
            psi,
        ]

    def derivative(self, x, u):
        th, v, w, phi, d, phid, dd = (x[i] for i in range(2, 9))
        a, xi = u[0], u[1]
        sin_th, cos_th = ca.sin(th), ca.cos(th)
        psi = th + phi
        sin_psi, cos_psi = ca.sin(psi), ca.cos(psi)
        psi_dot = w + phid
        s = self.s
        rc = [cos_psi * s + sin_psi * d, sin_psi * s - cos_psi * d]
        src = [-rc[1], rc[0]]
        vo = [
            v * cos_th + psi_dot * src[0] + sin_psi * dd,
            v * sin_th + psi_dot * src[1] - cos_psi * dd,
        ]
        vw = v * w
        pw2 = psi_dot * psi_dot
        two_pd_dd = psi_dot * dd * 2.0
        b = [
            a * cos_th - vw * sin_th + xi * src[0] - pw2 * rc[0] + two_pd_dd * cos_psi,
            a * sin_th + vw * cos_th + xi * src[1] - pw2 * rc[1] + two_pd_dd * sin_psi,
        ]
        # Ground friction wrench (docs/model.md section 3).
        hw, hl = self.depth / 2.0, self.width / 2.0
        wrench = [0, 0, 0]
        for sx, sy in ((1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)):
            cx = cos_psi * (sx * hw) - sin_psi * (sy * hl)
            cy = sin_psi * (sx * hw) + cos_psi * (sy * hl)
            vx = vo[0] - psi_dot * cy
            vy = vo[1] + psi_dot * cx
            if self.friction_model == "tanh":
                fx = ca.tanh(vx * (self.steep / 2.0)) * (-self.corner_friction)
                fy = ca.tanh(vy * (self.steep / 2.0)) * (-self.corner_friction)
            else:
                eps = 1.0 / self.steep
                scale = (1.0 / ca.sqrt(vx * vx + vy * vy + eps * eps)) * (-self.corner_friction)
                fx, fy = vx * scale, vy * scale
            wrench[0] += fx
            wrench[1] += fy
            wrench[2] += cx * fy - cy * fx
        # (J_qᵀ M J_q) q̈ = J_qᵀ (w_g - M b), solved in closed form.
        m, inertia = self.mass, self.inertia
        g = [wrench[0] - b[0] * m, wrench[1] - b[1] * m, wrench[2] - xi * inertia]
        r1 = src[0] * g[0] + src[1] * g[1] + g[2]
        r2 = sin_psi * g[0] - cos_psi * g[1]
        d2 = d * d
        inv_det = 1.0 / (d2 * (m * m) + m * inertia)
        phi_dd = (r1 * m + r2 * (m * s)) * inv_det
        d_dd = (r1 * (m * s) + r2 * ((d2 + s * s) * m + inertia)) * inv_det
        return ca.vertcat(v * cos_th, v * sin_th, w, a, xi, phid, dd, phi_dd, d_dd)

    def rk4(self, x, u, dt: float, substeps: int):
        n = max(substeps, 1)
        h = dt / n
        for _ in range(n):
            k1 = self.derivative(x, u)
            k2 = self.derivative(x + k1 * (h / 2.0), u)
            k3 = self.derivative(x + k2 * (h / 2.0), u)
            k4 = self.derivative(x + k3 * h, u)
            x = x + (k1 + (k2 + k3) * 2.0 + k4) * (h / 6.0)
        return x


# --------------------------------------------------------------------------
# The OCP (server/src/ocp.rs, pose goal, free mode).


def triangle_nnz(sp) -> int:
    """Nonzeros of one triangle (diagonal included) of a symmetric pattern,
    whether CasADi stores both triangles or one."""
    rows, cols = sp.get_triplet()
    return max(sum(r >= c for r, c in zip(rows, cols)), sum(r <= c for r, c in zip(rows, cols)))


def nnz_ours(n: int, stage_weight: float = 0.0) -> dict | None:
    """Nonzeros our PushProblem declares (ocp.rs `visit_jacobian`,
    `build_hessian_structure`) for the pose goal with no stage cost: per
    interval k ≥ 1 the gap rows take a unit on x(k+1), both controls and the
    columns c ≥ 2 or c = i of x(k); the Hessian a dense lower triangle over
    the interval's 9 reduced inputs [θ, v, ω, φ, d, φ̇, ḋ, a, ξ] (the
    controls alone at k = 0), plus the terminal cost's 5x5 pose block."""
    if stage_weight > 0.0:
        return None  # every state then has a pose block; not counted here
    jac = NX * (1 + NU) + (n - 1) * (NX * (1 + NU + 7) + 2)
    hess = 3 + (n - 1) * 45 + 15
    return {"jac_g": jac, "hess_l_triangle": hess}


def compile_nlp(nlp: dict, directory: Path, lock: str) -> Path:
    """C code of the NLP's functions (CasADi's `generate_dependencies`)
    compiled once into a shared library with gcc -O1 (about ten minutes for
    the ~1.5 million lines, most of them the exact Hessian; -O3 took about
    14). Reused while the generated code is unchanged."""
    directory.mkdir(parents=True, exist_ok=True)
    probe = ca.nlpsol("codegen", "ipopt", nlp, {"print_time": False})
    c_file = directory / "nlp.c"
    with contextlib.chdir(directory):  # generate_dependencies writes here
        probe.generate_dependencies(c_file.name, {})
    digest = hashlib.sha256(c_file.read_bytes()).hexdigest()[:16]
    so = directory / f"nlp_{digest}_O1.so"
    if not so.exists():
        print(f"compiling {c_file} ({c_file.stat().st_size / 1e6:.0f} MB) with gcc -O1 ...", flush=True)
        t0 = time.perf_counter()
        with cpu_lock(lock):
            subprocess.run(["gcc", "-O1", "-fPIC", "-shared", str(c_file), "-o", str(so) + ".tmp"], check=True)
        Path(str(so) + ".tmp").replace(so)
        print(f"compiled in {time.perf_counter() - t0:.0f} s", flush=True)
    return so


class CasadiOcp:
    """The NLP of ocp.rs and two Ipopt instances built once: one for cold
    starts (``warm_start_init_point no``, ``mu_init 0.1``), one for warm
    steps (``yes``, ``1e-6``), as our solver switches per solve."""

    def __init__(self, cfg: dict, codegen: Path | None = None, lock: str = ""):
        mpc, robot = cfg["mpc"], cfg["robot"]
        if mpc["mode"] != "free":
            raise SystemExit("only mpc.mode = free is built here")
        if mpc["min_push_force"] is not None:
            raise SystemExit("mpc.min_push_force is not built here")
        if mpc["hessian"] != "exact":
            raise SystemExit("only mpc.hessian = exact is built here")
        if mpc["routes"]:
            raise SystemExit("routes make a tracking problem: run with mpc.routes = false")
        self.cfg = cfg
        self.model = PushModel(cfg)
        self.n = n = mpc["horizon"]
        self.dt = mpc["dt"]
        self.substeps = mpc["substeps"]
        self.q, self.r = mpc["q"], mpc["r"]
        self.stage_weight = mpc["stage_position_weight"]
        self.robot = robot
        phi_max = math.radians(mpc["phi_max_deg"])
        d_max = cfg["object"]["width"] / 2.0 - mpc["d_margin"]

        # Variable bounds, as ocp.rs `build` (its ±1e20 are Ipopt's infinity).
        self.lbx = np.full(BLOCK * n, -INF)
        self.ubx = np.full(BLOCK * n, INF)
        for k in range(n):
            u = u_index(k)
            self.lbx[u], self.ubx[u] = -robot["a_max"], robot["a_max"]
            self.lbx[u + 1], self.ubx[u + 1] = -robot["xi_max"], robot["xi_max"]
            x = x_index(k + 1)
            self.lbx[x + IX_V], self.ubx[x + IX_V] = 0.0, robot["v_max"]
            self.lbx[x + IX_OMEGA], self.ubx[x + IX_OMEGA] = -robot["omega_max"], robot["omega_max"]
            self.lbx[x + IX_PHI], self.ubx[x + IX_PHI] = -phi_max, phi_max
            self.lbx[x + IX_D], self.ubx[x + IX_D] = -d_max, d_max
        # Shooting gaps x(k+1) - F(x(k), u(k)) = 0, 9 per interval.
        self.lbg = np.zeros(NX * n)
        self.ubg = np.zeros(NX * n)

        xs, us = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
        self.F = ca.Function("F", [xs, us], [self.model.rk4(xs, us, self.dt, self.substeps)])
        self.pose = ca.Function("pose", [xs], [ca.vertcat(*self.model.object_pose(xs))])

        w = ca.SX.sym("w", BLOCK * n)
        p = ca.SX.sym("p", NX + 3)  # [x0, goal]
        x0, goal = p[:NX], p[NX:]
        f = 0
        gaps = []
        x_prev = x0
        for k in range(n):
            uk = w[u_index(k) : u_index(k) + NU]
            xk1 = w[x_index(k + 1) : x_index(k + 1) + NX]
            f += self.r[0] * uk[0] * uk[0] + self.r[1] * uk[1] * uk[1]
            if k + 1 == n or self.stage_weight > 0.0:
                f += self._pose_cost(self.model.object_pose(xk1), goal, k + 1 == n)
            gaps.append(xk1 - self.F(x_prev, uk))
            x_prev = xk1
        g = ca.vertcat(*gaps)
        self.f_fun = ca.Function("f", [w, p], [f])
        self.g_fun = ca.Function("g", [w, p], [g])
        nlp = {"x": w, "p": p, "f": f, "g": g}
        self.nlp = nlp

        tol = mpc["tol"]
        ipopt = {
            "print_level": 0,
            "sb": "yes",
            "tol": tol,
            "acceptable_tol": tol * ACCEPTABLE_TOL_FACTOR,
            "acceptable_iter": ACCEPTABLE_ITER,
            "max_iter": mpc["max_iter"],
            "hessian_approximation": "exact",
            "mu_strategy": "monotone",
            "linear_solver": "mumps",
            "warm_start_bound_push": WARM_START_BOUND_PUSH,
            "warm_start_bound_frac": WARM_START_BOUND_PUSH,
            "warm_start_slack_bound_push": WARM_START_BOUND_PUSH,
            "warm_start_slack_bound_frac": WARM_START_BOUND_PUSH,
            "warm_start_mult_bound_push": WARM_START_MULT_BOUND_PUSH,
            **MUMPS_OPTIONS,
        }
        common = {
            "print_time": False,
            # Timing statistics (t_wall_total and per-callback times) without
            # printing them.
            "record_time": True,
            # Parametric sensitivities are not needed; computing them would
            # add a step after every solve that ours does not have.
            "calc_lam_p": False,
        }
        # What Ipopt is given: the SX expressions (evaluated by CasADi's
        # virtual machine, the default) or a shared library of their C code.
        source = nlp
        self.ipopt_options = ipopt
        self.so = None
        t0 = time.perf_counter()
        if codegen is not None:
            self.so = compile_nlp(nlp, codegen, lock)
            source = str(self.so)
        self.cold = ca.nlpsol(
            "cold", "ipopt", source,
            {**common, "ipopt": {**ipopt, "warm_start_init_point": "no", "mu_init": MU_INIT_COLD}},
        )
        self.warm = ca.nlpsol(
            "warm", "ipopt", source,
            {**common, "ipopt": {**ipopt, "warm_start_init_point": "yes", "mu_init": MU_INIT_WARM}},
        )
        self.build_s = time.perf_counter() - t0
        # Nonzeros Ipopt sees (CasADi's structural sparsity; ours declares
        # dense per-interval blocks, see nnz_ours).
        self.nnz_casadi = {
            "jac_g": self.warm.get_function("nlp_jac_g").sparsity_out(1).nnz(),
            "hess_l_triangle": triangle_nnz(self.warm.get_function("nlp_hess_l").sparsity_out(0)),
        }

    def _pose_cost(self, pose, goal, terminal: bool):
        dx, dy = pose[0] - goal[0], pose[1] - goal[1]
        c = (dx * dx + dy * dy) * self.stage_weight if self.stage_weight > 0.0 else 0
        if terminal:
            c += dx * dx * self.q[0] + dy * dy * self.q[1]
            if self.q[2] != 0.0:
                c += (ca.cos(pose[2] - goal[2]) * -1.0 + 1.0) * (2.0 * self.q[2])
        return c

    # -- numbers ----------------------------------------------------------

    def step(self, x, u) -> np.ndarray:
        return np.array(self.F(x, u)).ravel()

    def object_pose(self, x) -> np.ndarray:
        return np.array(self.pose(x)).ravel()

    def clamp_state_bounds(self, x: np.ndarray) -> np.ndarray:
        """controller.rs `adjust`: the measured v, ω, φ, d moved into bounds."""
        x = np.array(x, dtype=float)
        x1 = x_index(1)
        for i in (IX_V, IX_OMEGA, IX_PHI, IX_D):
            x[i] = min(max(x[i], self.lbx[x1 + i]), self.ubx[x1 + i])
        return x

    def state(self, w: np.ndarray, x0: np.ndarray, k: int) -> np.ndarray:
        return x0 if k == 0 else w[x_index(k) : x_index(k) + NX]

    def rollout(self, x0: np.ndarray, policy) -> np.ndarray:
        """ocp.rs `rollout_into`: the policy's controls, clamped, rolled out
        with the OCP's own dynamics, states clamped into their bounds."""
        w = np.zeros(BLOCK * self.n)
        x = np.array(x0, dtype=float)
        for k in range(self.n):
            raw = policy(k, x)
            u = u_index(k)
            for j in range(NU):
                w[u + j] = min(max(raw[j], self.lbx[u + j]), self.ubx[u + j])
            x = self.step(x, w[u : u + NU])
            xi = x_index(k + 1)
            x = np.minimum(np.maximum(x, self.lbx[xi : xi + NX]), self.ubx[xi : xi + NX])
            w[xi : xi + NX] = x
        return w

    def guess_order(self, x0, goal):
        """controller.rs `guess_order`: turn directions, towards the goal first."""
        bearing = wrap_angle(math.atan2(goal[1] - x0[IX_Y], goal[0] - x0[IX_X]) - x0[IX_THETA])
        if bearing > 0.2:
            return [1.0, 0.0, -1.0]
        if bearing < -0.2:
            return [-1.0, 0.0, 1.0]
        return [0.0, 1.0, -1.0]

    def guess(self, x0, turn: float) -> np.ndarray:
        """controller.rs `set_guess`: accelerate to half speed while turning
        towards turn · ω_max / 2."""
        v_target = self.robot["v_max"] / 2.0
        w_target = turn * self.robot["omega_max"] / 2.0
        dt = self.dt
        return self.rollout(
            x0, lambda _k, x: [(v_target - x[IX_V]) / dt, (w_target - x[IX_OMEGA]) / dt]
        )

    def is_stuck(self, w, x0, goal) -> bool:
        start = self.object_pose(x0)
        end = self.object_pose(self.state(w, x0, self.n))
        motion = math.hypot(end[0] - start[0], end[1] - start[1])
        distance = math.hypot(goal[0] - start[0], goal[1] - start[1])
        return motion < STUCK_MOTION and distance > STUCK_DISTANCE

    def shift(self, prev: dict, x0: np.ndarray) -> dict:
        """controller.rs `shift_solution` by one interval: every block one
        earlier, the last repeated, the tail state rolled forward under the
        repeated control and clamped. Multipliers are shifted the same way
        (CasADi's lam_x holds z_U - z_L in one vector)."""
        n = self.n

        def shifted(v, width):
            return np.concatenate([v[width:], v[-width:]])

        w = shifted(prev["x"], BLOCK)
        j = n - 1
        xj = self.state(w, x0, j)
        nxt = self.step(xj, w[u_index(j) : u_index(j) + NU])
        xi = x_index(j + 1)
        w[xi : xi + NX] = np.minimum(np.maximum(nxt, self.lbx[xi : xi + NX]), self.ubx[xi : xi + NX])
        return {
            "x": w,
            "lam_x": shifted(prev["lam_x"], BLOCK),
            "lam_g": shifted(prev["lam_g"], NX),
        }

    def solve(self, solver, x0, goal, start: dict) -> dict:
        p = np.concatenate([x0, goal])
        args = {"x0": start["x"], "p": p, "lbx": self.lbx, "ubx": self.ubx, "lbg": self.lbg, "ubg": self.ubg}
        if "lam_x" in start:
            args["lam_x0"] = start["lam_x"]
            args["lam_g0"] = start["lam_g"]
        t0 = time.perf_counter()
        out = solver(**args)
        wall = time.perf_counter() - t0
        st = solver.stats()
        x = np.array(out["x"]).ravel()
        x1 = x_index(1)
        return {
            "x": x,
            "lam_x": np.array(out["lam_x"]).ravel(),
            "lam_g": np.array(out["lam_g"]).ravel(),
            "f": float(out["f"]),
            "wall_ms": wall * 1e3,
            "t_wall_total_ms": st["t_wall_total"] * 1e3,
            "callbacks_ms": 1e3 * sum(
                st.get(f"t_wall_{k}", 0.0)
                for k in ("nlp_f", "nlp_g", "nlp_grad_f", "nlp_jac_g", "nlp_hess_l", "nlp_grad")
            ),
            "iterations": int(st["iter_count"]),
            "status": st["return_status"],
            "success": bool(st["success"]),
            "v": float(x[x1 + IX_V]),
            "omega": float(x[x1 + IX_OMEGA]),
        }

    def solve_cold(self, x0, goal) -> dict:
        """The first step as our controller makes it with no warm start and
        no template: the rollout guesses in order, until a plan moves the box."""
        total = None
        for turn in self.guess_order(x0, goal):
            res = self.solve(self.cold, x0, goal, {"x": self.guess(x0, turn)})
            if total is None:
                total = dict(res, solves=1)
            else:
                for key in ("wall_ms", "t_wall_total_ms", "callbacks_ms", "iterations"):
                    total[key] += res[key]
                total["solves"] += 1
                total.update({k: res[k] for k in ("x", "lam_x", "lam_g", "f", "status", "success", "v", "omega")})
            if res["success"] and not self.is_stuck(res["x"], x0, goal):
                break
        return total


# --------------------------------------------------------------------------
# Running, locking, statistics.


def uptime() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


@contextlib.contextmanager
def cpu_lock(path: str):
    """Holds flock(2) on `path`, the lock `flock(1)` takes on the same file."""
    if not path:
        yield
        return
    with open(path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def effective_config(binary: str, partial: dict) -> dict:
    out = subprocess.run([binary, "config"], input=json.dumps(partial), capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


def run_bench(binary: str, config_path: Path, scenario: str, trace: Path) -> list[dict]:
    cmd = [binary, "bench", "--plant", "model", "--rows", "nominal", "--scenario", scenario,
           "--config", str(config_path), "--trace", str(trace), "--json"]
    subprocess.run(cmd, capture_output=True, text=True, check=True)
    return [json.loads(line) for line in trace.read_text().splitlines() if line.strip()]


def run_plan(binary: str, partial: dict, state, goal) -> dict:
    req = {"config": partial, "state": list(map(float, state)), "goal": list(map(float, goal))}
    out = subprocess.run([binary, "plan"], input=json.dumps(req), capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


def latency(values) -> dict:
    a = np.asarray(values, dtype=float)
    if a.size == 0:
        return {}
    q = np.percentile(a, [50, 90, 99])
    return {"n": int(a.size), "p50": float(q[0]), "p90": float(q[1]), "p99": float(q[2]),
            "max": float(a.max()), "mean": float(a.mean())}


def summary(ours_ms, ours_it, cas_wall, cas_total, cas_it, cas_cb) -> dict:
    o, cw, ct = latency(ours_ms), latency(cas_wall), latency(cas_total)
    ours_it, cas_it = np.asarray(ours_it, dtype=float), np.asarray(cas_it, dtype=float)
    diff = cas_it - ours_it

    def per_iteration(ms, it):
        ms = np.asarray(ms, dtype=float)
        keep = it > 0
        return float(np.median(ms[keep] / it[keep]))

    return {
        "ours_ms": o,
        "ours_iterations_median": float(np.median(ours_it)),
        "ours_iterations_mean": float(ours_it.mean()),
        "ours_ms_per_iteration_median": per_iteration(ours_ms, ours_it),
        "casadi_wall_ms": cw,
        "casadi_t_wall_total_ms": ct,
        "casadi_callbacks_ms_median": float(np.median(cas_cb)),
        "casadi_outside_callbacks_ms_median": float(np.median(np.asarray(cas_total) - np.asarray(cas_cb))),
        "casadi_iterations_median": float(np.median(cas_it)),
        "casadi_iterations_mean": float(cas_it.mean()),
        "casadi_wall_ms_per_iteration_median": per_iteration(cas_wall, cas_it),
        "iterations_casadi_minus_ours": {"equal": int((diff == 0).sum()), "casadi_more": int((diff > 0).sum()),
                                         "casadi_fewer": int((diff < 0).sum()),
                                         "max_abs": float(np.abs(diff).max())},
        "ratio_casadi_wall_over_ours": {k: cw[k] / o[k] for k in ("p50", "p90", "p99", "max")},
        "ratio_casadi_t_wall_total_over_ours": {k: ct[k] / o[k] for k in ("p50", "p90", "p99", "max")},
    }


def goal_of(ocp: CasadiOcp, scenario: str, start_state) -> np.ndarray:
    distance, bearing = scenario_goal_spec(scenario)
    p = ocp.object_pose(start_state)
    b = math.radians(bearing) + p[2]
    return np.array([p[0] + distance * math.cos(b), p[1] + distance * math.sin(b), 0.0])


def replay(ocp: CasadiOcp, trace: list[dict], goal) -> list[dict]:
    """CasADi at every state of a trace: cold at the first, warm after."""
    results = []
    prev = None
    for k, rec in enumerate(trace):
        x0 = ocp.clamp_state_bounds(rec["state"])
        if prev is None:
            res = ocp.solve_cold(x0, goal)
        else:
            res = ocp.solve(ocp.warm, x0, goal, ocp.shift(prev, x0))
            res["solves"] = 1
        prev = res
        results.append(res)
    return results


def warm_steps(trace: list[dict]) -> list[int]:
    """Steps after the first that our controller solved once from the warm
    start, planning from the traced state (no delay prediction)."""
    return [k for k, r in enumerate(trace) if k > 0 and r["solves"] == 1 and not r["restarted"]
            and r["delay_periods"] == 0]


def equality_checks(ocp: CasadiOcp, binary: str, partial: dict, trace, goal, casadi_runs, steps) -> list[dict]:
    rows = []
    for k in steps:
        x0 = ocp.clamp_state_bounds(trace[k]["state"])
        ours = run_plan(binary, partial, trace[k]["state"], goal)
        xs, us = np.array(ours["plan"]["x"]), np.array(ours["plan"]["u"])
        w = np.zeros(BLOCK * ocp.n)
        for j in range(ocp.n):
            w[u_index(j) : u_index(j) + NU] = us[j]
            w[x_index(j + 1) : x_index(j + 1) + NX] = xs[j + 1]
        p = np.concatenate([x0, goal])
        f_at_ours = float(ocp.f_fun(w, p))
        gaps = np.abs(np.array(ocp.g_fun(w, p)).ravel())
        cold = ocp.solve_cold(x0, goal)
        warm = casadi_runs[k]
        rows.append({
            "step": k,
            "x0_used_by_plan": [float(v) for v in xs[0]],
            "x0_max_diff": float(np.max(np.abs(xs[0] - x0))),
            "ours_plan": {"cost": ours["cost"], "v": ours["v"], "omega": ours["omega"],
                          "iterations": ours["iterations"], "solves": ours["solves"], "status": ours["status"]},
            "casadi_objective_at_our_plan": f_at_ours,
            "objective_rel_diff_at_our_plan": abs(f_at_ours - ours["cost"]) / max(abs(ours["cost"]), 1e-12),
            "casadi_max_gap_at_our_plan": float(gaps.max()),
            "casadi_cold": {"f": cold["f"], "v": cold["v"], "omega": cold["omega"], "iterations": cold["iterations"],
                            "solves": cold["solves"], "status": cold["status"]},
            "cold_objective_rel_diff": abs(cold["f"] - ours["cost"]) / max(abs(ours["cost"]), 1e-12),
            "cold_dv": abs(cold["v"] - ours["v"]),
            "cold_domega": abs(cold["omega"] - ours["omega"]),
            "cold_plan_max_state_diff": float(np.max(np.abs(cold["x"] - w))),
            "casadi_warm_chain": {"f": warm["f"], "v": warm["v"], "omega": warm["omega"]},
            "warm_chain_objective_rel_diff": abs(warm["f"] - ours["cost"]) / max(abs(ours["cost"]), 1e-12),
        })
    return rows


def command_agreement(trace, runs) -> dict:
    dv = np.array([abs(r["v"] - t["v"]) for t, r in zip(trace, runs)])
    dw = np.array([abs(r["omega"] - t["omega"]) for t, r in zip(trace, runs)])
    return {"steps": int(dv.size), "dv_median": float(np.median(dv)), "dv_max": float(dv.max()),
            "domega_median": float(np.median(dw)), "domega_max": float(dw.max()),
            "dv_max_step": int(dv.argmax()), "domega_max_step": int(dw.argmax())}


def main() -> int:
    repo = Path(__file__).resolve().parents[3]
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bin", default=str(repo / "target/release/freepush-server"),
                    help="freepush-server binary (use a copy, the build may replace the original)")
    ap.add_argument("--scenario", action="append", help="pose-goal scenario (repeatable); default left30_1.5m")
    ap.add_argument("--rounds", type=int, default=2, help="rounds of ours then CasADi (default 2)")
    ap.add_argument("--lock", default="/tmp/freepush-cpu.lock", help="CPU lock file ('' for none)")
    ap.add_argument("--work", default=None, help="directory for the configuration and traces (default: a temp dir)")
    ap.add_argument("--out", default=None, help="JSON results file (default: WORK/results.json)")
    ap.add_argument("--linear-solver", choices=["mumps", "structured"], default=None,
                    help="our mpc.linear_solver (default: the configuration's); CasADi's Ipopt keeps MUMPS")
    ap.add_argument("--check-steps", type=int, default=4, help="steps per scenario for the plan checks (default 4)")
    ap.add_argument("--codegen", metavar="DIR", default=None,
                    help="evaluate CasADi's NLP functions from their C code, compiled with gcc -O1 into a shared "
                         "library in DIR (about 10 minutes of CPU once; reused while the code is unchanged), "
                         "instead of CasADi's SX virtual machine (the default)")
    args = ap.parse_args()
    scenarios = args.scenario or ["left30_1.5m"]
    for s in scenarios:
        scenario_goal_spec(s)
    work = Path(args.work or tempfile.mkdtemp(prefix="freepush-casadi-"))
    work.mkdir(parents=True, exist_ok=True)
    out_path = Path(args.out) if args.out else work / "results.json"
    config_path = work / "bench_config.json"
    if args.linear_solver:
        BENCH_CONFIG["mpc"]["linear_solver"] = args.linear_solver
    config_path.write_text(json.dumps(BENCH_CONFIG))

    cfg = effective_config(args.bin, BENCH_CONFIG)
    print(f"casadi {ca.__version__}, numpy {np.__version__}, binary {args.bin}", flush=True)
    ocp = CasadiOcp(cfg, codegen=Path(args.codegen) if args.codegen else None, lock=args.lock)
    evaluation = f"C code {ocp.so}" if args.codegen else "SX virtual machine"
    print(f"CasADi NLP: {ocp.warm.size_in(0)[0]} variables, {ocp.lbg.size} constraints, "
          f"nonzeros {ocp.nnz_casadi} (ours {nnz_ours(ocp.n, ocp.stage_weight)}); functions by {evaluation}; "
          f"solvers built in {ocp.build_s:.2f} s", flush=True)

    results = {
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "casadi_version": ca.__version__,
        "binary": args.bin,
        "casadi_evaluation": evaluation,
        "nonzeros": {"casadi": ocp.nnz_casadi, "ours": nnz_ours(ocp.n, ocp.stage_weight)},
        "ipopt_options_shared": ocp.ipopt_options,
        "bench_config": BENCH_CONFIG,
        "effective_config": cfg,
        "phases": [],
        "scenarios": {},
    }
    traces, runs = run_rounds(ocp, args, scenarios, work, config_path, results["phases"])
    pooled_all = {key: [] for key in COLUMNS}
    for scenario in scenarios:
        sres = analyse_scenario(traces[scenario], runs[scenario], pooled_all)
        ref = traces[scenario][0]
        goal = goal_of(ocp, scenario, ref[0]["state"])
        sres["goal"] = goal.tolist()
        n = len(ref)
        steps = sorted({round(i * (n - 1) / max(args.check_steps - 1, 1)) for i in range(args.check_steps)})
        with cpu_lock(args.lock):
            sres["equality_checks"] = equality_checks(ocp, args.bin, BENCH_CONFIG, ref, goal,
                                                      runs[scenario][0], steps)
        results["scenarios"][scenario] = sres
    results["pooled_all_scenarios"] = summary(*(pooled_all[key] for key in COLUMNS))
    print_report(results, scenarios)
    out_path.write_text(json.dumps(results, indent=1))
    print(f"\nwritten {out_path}")
    return 0


def run_rounds(ocp, args, scenarios, work: Path, config_path: Path, phases: list):
    """Alternates ours (a bench run writing a trace) and CasADi (replaying
    it), scenario by scenario, for every round; each phase holds the lock
    and is bracketed by `uptime`."""
    traces, runs = {}, {}
    for rnd in range(1, args.rounds + 1):
        for scenario in scenarios:
            trace_path = work / f"trace_{scenario}_round{rnd}.jsonl"
            with cpu_lock(args.lock):
                before = uptime()
                trace = run_bench(args.bin, config_path, scenario, trace_path)
                after = uptime()
            phases.append({"round": rnd, "solver": "ours", "scenario": scenario, "uptime_before": before,
                           "uptime_after": after, "trace": str(trace_path)})
            print(f"round {rnd} ours   {scenario}: {len(trace)} steps | {before} | {after}", flush=True)
            goal = goal_of(ocp, scenario, trace[0]["state"])
            with cpu_lock(args.lock):
                before = uptime()
                res = replay(ocp, trace, goal)
                after = uptime()
            phases.append({"round": rnd, "solver": "casadi", "scenario": scenario, "uptime_before": before,
                           "uptime_after": after})
            print(f"round {rnd} casadi {scenario}: {len(res)} steps | {before} | {after}", flush=True)
            traces.setdefault(scenario, []).append(trace)
            runs.setdefault(scenario, []).append(res)
    return traces, runs


# Per-step columns of the warm-step statistics, in `summary`'s argument order.
COLUMNS = ("ours", "ours_it", "wall", "total", "it", "cb")


def analyse_scenario(traces, runs, pooled_all) -> dict:
    sres = {"rounds": []}
    pooled = {key: [] for key in COLUMNS}
    ref = traces[0]
    for rnd, (trace, res) in enumerate(zip(traces, runs), start=1):
        same = len(trace) == len(ref) and all(
            np.allclose(a["state"], b["state"], rtol=0, atol=1e-12) for a, b in zip(trace, ref))
        steps = warm_steps(trace)
        cols = {
            "ours": [trace[k]["solve_ms"] for k in steps],
            "ours_it": [trace[k]["iterations"] for k in steps],
            "wall": [res[k]["wall_ms"] for k in steps],
            "total": [res[k]["t_wall_total_ms"] for k in steps],
            "it": [res[k]["iterations"] for k in steps],
            "cb": [res[k]["callbacks_ms"] for k in steps],
        }
        for key in COLUMNS:
            pooled[key] += cols[key]
            pooled_all[key] += cols[key]
        statuses, counts = np.unique([t["status"] for t in trace], return_counts=True)
        sres["rounds"].append({
            "round": rnd,
            "steps": len(trace),
            "warm_steps": len(steps),
            "same_states_as_round1": bool(same),
            "ours_status_counts": {str(k): int(v) for k, v in zip(statuses, counts)},
            "casadi_failed_steps": sum(1 for r in res if not r["success"]),
            "casadi_failed_statuses": sorted({r["status"] for r in res if not r["success"]}),
            "warm": summary(*(cols[key] for key in COLUMNS)),
            "cold_ours": {"solve_ms": trace[0]["solve_ms"], "iterations": trace[0]["iterations"],
                          "solves": trace[0]["solves"], "status": trace[0]["status"]},
            "cold_casadi": {k: res[0][k] for k in ("wall_ms", "t_wall_total_ms", "iterations", "solves", "status")},
            "command_agreement": command_agreement(trace, res),
        })
    sres["pooled"] = summary(*(pooled[key] for key in COLUMNS))
    return sres


def print_report(results: dict, scenarios) -> None:
    print("\nwarm steps, solve time in ms; CasADi wall = perf_counter around the call, t_wall = its t_wall_total")
    print(f"{'scenario':26} {'rnd':>3} {'solver':>13} {'p50':>7} {'p90':>7} {'p99':>7} {'max':>7} "
          f"{'it_p50':>6} {'ms/it':>6} | {'cold_ms':>8} {'cold_it':>7}")
    for scenario in scenarios:
        for r in results["scenarios"][scenario]["rounds"]:
            s, co, cc = r["warm"], r["cold_ours"], r["cold_casadi"]
            rows = [("ours", s["ours_ms"], s["ours_iterations_median"], s["ours_ms_per_iteration_median"],
                     co["solve_ms"], co["iterations"]),
                    ("casadi wall", s["casadi_wall_ms"], s["casadi_iterations_median"],
                     s["casadi_wall_ms_per_iteration_median"], cc["wall_ms"], cc["iterations"]),
                    ("casadi t_wall", s["casadi_t_wall_total_ms"], s["casadi_iterations_median"], math.nan,
                     cc["t_wall_total_ms"], cc["iterations"])]
            for i, (name, lat, it, per_it, cold, cold_it) in enumerate(rows):
                label = (scenario, str(r["round"])) if i == 0 else ("", "")
                print(f"{label[0]:26} {label[1]:>3} {name:>13} {lat['p50']:7.2f} {lat['p90']:7.2f} "
                      f"{lat['p99']:7.2f} {lat['max']:7.2f} {it:6.1f} {per_it:6.2f} | {cold:8.2f} {cold_it:7d}")
            ratio = s["ratio_casadi_wall_over_ours"]
            print(f"{'':26} {'':>3} {'ratio wall':>13} {ratio['p50']:7.2f} {ratio['p90']:7.2f} "
                  f"{ratio['p99']:7.2f} {ratio['max']:7.2f} | cold {cc['wall_ms'] / co['solve_ms']:.2f}")

    print("\npooled over rounds (warm steps), ms")
    print(f"{'scenario':26} {'n':>4} | {'ours p50':>8} {'p90':>6} {'p99':>6} {'max':>6} {'it':>4} | "
          f"{'CasADi p50':>10} {'p90':>6} {'p99':>6} {'max':>6} {'it':>4} | {'ratio p50':>9} {'p99':>5} "
          f"| {'t_wall ratio p50':>16} {'p99':>5} | {'same it':>7}")
    for name, s in [*((sc, results["scenarios"][sc]["pooled"]) for sc in scenarios),
                    ("all", results["pooled_all_scenarios"])]:
        o, c = s["ours_ms"], s["casadi_wall_ms"]
        r, rt = s["ratio_casadi_wall_over_ours"], s["ratio_casadi_t_wall_total_over_ours"]
        same = s["iterations_casadi_minus_ours"]["equal"] / o["n"]
        print(f"{name:26} {o['n']:4d} | {o['p50']:8.2f} {o['p90']:6.2f} {o['p99']:6.2f} {o['max']:6.2f} "
              f"{s['ours_iterations_median']:4.1f} | {c['p50']:10.2f} {c['p90']:6.2f} {c['p99']:6.2f} "
              f"{c['max']:6.2f} {s['casadi_iterations_median']:4.1f} | {r['p50']:9.2f} {r['p99']:5.2f} | "
              f"{rt['p50']:16.2f} {rt['p99']:5.2f} | {same:7.0%}")

    print("\nOCP equality at sampled steps: our `plan` (cold) solution evaluated in CasADi's NLP, and CasADi")
    print("solved cold from the same rollout guess (relative objective differences, absolute dv, domega)")
    print(f"{'scenario':26} {'step':>4} {'our cost':>11} {'f(ours) rel':>11} {'max gap':>9} | "
          f"{'cold f rel':>10} {'dv':>8} {'domega':>8} {'max|dw|':>8} {'it o/c':>7} status ours/CasADi")
    for scenario in scenarios:
        for row in results["scenarios"][scenario]["equality_checks"]:
            print(f"{scenario:26} {row['step']:4d} {row['ours_plan']['cost']:11.5g} "
                  f"{row['objective_rel_diff_at_our_plan']:11.2e} {row['casadi_max_gap_at_our_plan']:9.2e} | "
                  f"{row['cold_objective_rel_diff']:10.2e} {row['cold_dv']:8.1e} {row['cold_domega']:8.1e} "
                  f"{row['cold_plan_max_state_diff']:8.1e} "
                  f"{row['ours_plan']['iterations']:3d}/{row['casadi_cold']['iterations']:<3d} "
                  f"{row['ours_plan']['status']}/{row['casadi_cold']['status']}")
    print("\nclosed loop: CasADi's first command (warm chain) against the one our controller sent, every step")
    for scenario in scenarios:
        for r in results["scenarios"][scenario]["rounds"]:
            a = r["command_agreement"]
            print(f"{scenario:26} round {r['round']}: |dv| median {a['dv_median']:.1e} max {a['dv_max']:.1e}, "
                  f"|domega| median {a['domega_median']:.1e} max {a['domega_max']:.1e}; CasADi failed steps "
                  f"{r['casadi_failed_steps']} {r['casadi_failed_statuses']}; states as round 1: "
                  f"{r['same_states_as_round1']}")


if __name__ == "__main__":
    sys.exit(main())
