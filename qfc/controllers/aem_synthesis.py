"""LMI synthesis of the AEM controller (27) and its GSTO observers (25): Theorems 3 and 4 of the thesis (2.4.3).

Observer, Theorem 3, (31): per output channel the GSTO error is a chain (A_bar, b_bar, c_bar) =
([[0, 1], [0, 0]], (0, 1)^T, (1, 0)); stacked over the three channels, A~ = diag(A_bar x3), B~ = diag(b_bar x3),
C~ = diag(c_bar x3). Find P = diag(P_1, P_2, P_3) > 0 (2x2 blocks) and Y = diag(y_1, y_2, y_3) (2x1 blocks) with

    [ P A~ + A~^T P - Y C~ - C~^T Y^T + gamma^2 I6 + alpha P    P B~    P B~ ]
    [                 *                                         -I3     0    ]  <= 0          (31)
    [                 *                                          *     -Q    ]

The observer gains are L = P^-1 Y: channel i's (k_1i, k_2i) = (L[2i, i], L[2i+1, i]); the thesis's T reorders
them into K^_1 = diag(k_1i), K^_2 = diag(k_2i). (Y is block diagonal so that the K^ come out diagonal as (25)
needs.)

Controller, Theorem 4, (32): with A = [[0, I3], [0, 0]], B = [0; I3] (6x6, 6x3), find P_bar > 0 (6x6), Y_bar (3x6):

    X = P_bar A^T + A P_bar + B Y_bar + Y_bar^T B^T + alpha_bar P_bar
    [ X   B    -B (Lambda B^T P_bar + Y_bar)   B               ]
    [ *  -I3    0                              0               ]  <= 0,  alpha_bar > gamma_bar^2     (32a,b)
    [ *   *    -M                              0               ]
    [ *   *     *                             -alpha_bar Q     ]

with M = (alpha_bar_eta - gamma_eta^2) S_eta for eta (32c), where S_eta > 0 also satisfies
[[-2 P_bar_eta + S_eta, I6], [I6, -I6]] <= 0 (32d). (32c) prints P_bar_xi inside the coupling block; it is
P_bar_eta (the eta LMI involves no xi variable). The gain is K = Y_bar P_bar^-1.

Erratum for (32a): as printed, M = alpha_bar_xi P_bar_xi. That LMI is infeasible for any K: per axis, the
Schur complement's (2,2) entry is (1/alpha_bar) m P_bar m^T + 1 + 1/(alpha_bar q) - 2 lambda p_22 with
m = (k_1, k_2 + lambda + alpha_bar), so the closed-loop gain's benefit is cancelled exactly by the cost of
feeding back the estimation error, and only 2 lambda p_22 (lambda = Lambda_xi = 0.021) could pay for the rest,
which the (1,1) and (1,2) entries forbid (``form="printed"`` reproduces this; tests/test_aem.py shows the
solver's infeasibility certificate). (32b)'s condition alpha_bar_xi > gamma_bar_xi^2 only makes sense if
gamma_bar_xi enters (32a) as gamma_eta enters (32c): the default ``form="as_eta"`` uses
M = (alpha_bar_xi - gamma_bar_xi^2) S_xi with S_xi constrained as (32d).
Among the feasible points the smallest attractive ellipsoid E(P_bar) is chosen: minimise trace(P_bar).

Defaults are the thesis's 2.4.4: gamma_xi = gamma_eta = 0.1, alpha_xi = 3, alpha_eta = 7, gamma_bar_xi = 0.1,
alpha_bar_xi = alpha_bar_eta = 0.75, Q_xi = 2.5 I3, Q_eta = 1.4085 I3. Solved with cvxpy (Clarabel, else SCS);
the thesis used YALMIP/SeDuMi. Strict inequalities are imposed with a margin ``margin`` (LMI <= -margin I).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

A_BAR = np.array([[0.0, 1.0], [0.0, 0.0]])
B_BAR = np.array([[0.0], [1.0]])
C_BAR = np.array([[1.0, 0.0]])


@dataclass
class AEMParameters:
    """The tuning constants of (31), (32); thesis 2.4.4 by default."""

    gamma_xi: float = 0.1
    gamma_eta: float = 0.1
    alpha_xi: float = 3.0
    alpha_eta: float = 7.0
    gamma_bar_xi: float = 0.1
    alpha_bar_xi: float = 0.75
    alpha_bar_eta: float = 0.75
    q_xi: float = 2.5
    q_eta: float = 1.4085
    lambda_xi: tuple[float, float, float] = (0.021,) * 3  # Lambda_xi of the model (SPEC section 2)
    lambda_eta: tuple[float, float, float] = (0.009 / 0.03, 0.009 / 0.03, 0.012 / 0.04)  # Lambda_eta


@dataclass
class ObserverLMISolution:
    P: np.ndarray  # (6, 6) block diagonal
    Y: np.ndarray  # (6, 3)
    k1: np.ndarray  # (3,) diagonal of K^_1
    k2: np.ndarray  # (3,) diagonal of K^_2
    status: str = ""


@dataclass
class ControllerLMISolution:
    P_bar: np.ndarray  # (6, 6)
    Y_bar: np.ndarray  # (3, 6)
    K: np.ndarray  # (3, 6) = Y_bar P_bar^-1
    S: np.ndarray | None = None  # (6, 6), eta only
    status: str = ""


@dataclass
class AEMSynthesis:
    params: AEMParameters
    observer_xi: ObserverLMISolution
    observer_eta: ObserverLMISolution
    controller_xi: ControllerLMISolution
    controller_eta: ControllerLMISolution
    solver: str = field(default="")
    form: str = "as_eta"


def stacked_chain() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A~, B~, C~ of (31): three decoupled (A_bar, b_bar, c_bar) chains."""
    eye = np.eye(3)
    return np.kron(eye, A_BAR), np.kron(eye, B_BAR), np.kron(eye, C_BAR)


def double_integrator() -> tuple[np.ndarray, np.ndarray]:
    """A, B of (22)."""
    A = np.zeros((6, 6))
    A[0:3, 3:6] = np.eye(3)
    B = np.vstack([np.zeros((3, 3)), np.eye(3)])
    return A, B


def observer_lmi_matrix(P: np.ndarray, Y: np.ndarray, gamma: float, alpha: float, Q: np.ndarray) -> np.ndarray:
    """The left-hand side of (31) (12 x 12) for given P, Y."""
    At, Bt, Ct = stacked_chain()
    top = P @ At + At.T @ P - Y @ Ct - Ct.T @ Y.T + gamma**2 * np.eye(6) + alpha * P
    PB = P @ Bt
    return np.block([[top, PB, PB], [PB.T, -np.eye(3), np.zeros((3, 3))], [PB.T, np.zeros((3, 3)), -Q]])


def controller_lmi_matrix(P_bar: np.ndarray, Y_bar: np.ndarray, alpha_bar: float, Lam: np.ndarray, Q: np.ndarray,
                          M: np.ndarray) -> np.ndarray:
    """The left-hand side of (32a)/(32c) (18 x 18); M is alpha_bar P_bar (xi) or (alpha_bar - gamma^2) S (eta)."""
    A, B = double_integrator()
    X = P_bar @ A.T + A @ P_bar + B @ Y_bar + Y_bar.T @ B.T + alpha_bar * P_bar
    C = -B @ (np.diag(Lam) @ B.T @ P_bar + Y_bar)
    z33, z36 = np.zeros((3, 3)), np.zeros((3, 6))
    return np.block([
        [X, B, C, B],
        [B.T, -np.eye(3), z36, z33],
        [C.T, z36.T, -M, z36.T],
        [B.T, z33, z36, -alpha_bar * Q],
    ])


def coupling_lmi_matrix(P_bar: np.ndarray, S: np.ndarray) -> np.ndarray:
    """The left-hand side of (32d)."""
    eye = np.eye(6)
    return np.block([[-2.0 * P_bar + S, eye], [eye, -eye]])


def _solve(problem, solver: str | None) -> str:
    import cvxpy as cp

    order = [solver] if solver else ["CLARABEL", "SCS"]
    last: Exception | None = None
    for name in order:
        if name not in cp.installed_solvers():
            continue
        try:
            problem.solve(solver=name)
        except cp.error.SolverError as exc:
            last = exc
            continue
        if problem.status in ("optimal", "optimal_inaccurate"):
            return name
        last = RuntimeError(f"{name}: {problem.status}")
    raise RuntimeError(f"the LMIs are infeasible or the solver failed: {last}")


def _sym(expr):
    return (expr + expr.T) / 2


OBSERVER_OBJECTIVES = ("max_logdet", "feasibility")


def solve_observer_lmi(gamma: float, alpha: float, q: float, margin: float = 1e-6, solver: str | None = None,
                       objective: str = "max_logdet") -> tuple[ObserverLMISolution, str]:
    """(31), gains L = P^-1 Y. The thesis states no objective (a YALMIP feasibility call, whose SeDuMi point
    cannot be reproduced). ``"max_logdet"``: maximise sum log det P_i subject to trace(P_i) <= 1, the roundest
    normalised Lyapunov level set; log det does not involve Y, so a second stage fixes that P and takes the
    smallest gains ||P^-1 Y||_F that keep (31) (a solver-independent point); ``"feasibility"``: the solver's
    point."""
    if objective not in OBSERVER_OBJECTIVES:
        raise ValueError(f"objective must be one of {', '.join(OBSERVER_OBJECTIVES)}, got {objective!r}")
    import cvxpy as cp

    blocks = [cp.Variable((2, 2), symmetric=True) for _ in range(3)]
    ys = [cp.Variable((2, 1)) for _ in range(3)]
    z22, z21 = np.zeros((2, 2)), np.zeros((2, 1))
    P = cp.bmat([[blocks[i] if i == j else z22 for j in range(3)] for i in range(3)])
    Y = cp.bmat([[ys[i] if i == j else z21 for j in range(3)] for i in range(3)])
    At, Bt, Ct = stacked_chain()
    Q = q * np.eye(3)
    top = P @ At + At.T @ P - Y @ Ct - Ct.T @ Y.T + gamma**2 * np.eye(6) + alpha * P
    PB = P @ Bt
    lmi = cp.bmat([[top, PB, PB], [PB.T, -np.eye(3), np.zeros((3, 3))], [PB.T, np.zeros((3, 3)), -Q]])
    cons = [_sym(lmi) << -margin * np.eye(12)] + [b >> margin * np.eye(2) for b in blocks]
    if objective == "max_logdet":
        cons += [cp.trace(b) <= 1.0 for b in blocks]
        prob = cp.Problem(cp.Maximize(sum(cp.log_det(b) for b in blocks)), cons)
        name = _solve(prob, solver)
        P_star = np.asarray(P.value)
        P_star = (P_star + P_star.T) / 2
        top = P_star @ At + At.T @ P_star - Y @ Ct - Ct.T @ Y.T + gamma**2 * np.eye(6) + alpha * P_star
        PB = P_star @ Bt
        lmi = cp.bmat([[top, PB, PB], [PB.T, -np.eye(3), np.zeros((3, 3))], [PB.T, np.zeros((3, 3)), -Q]])
        prob = cp.Problem(cp.Minimize(cp.norm(np.linalg.inv(P_star) @ Y, "fro")),
                          [_sym(lmi) << -0.5 * margin * np.eye(12)])
        name = _solve(prob, solver)
        Pv, Yv = P_star, np.asarray(Y.value)
    else:
        prob = cp.Problem(cp.Minimize(0), cons)
        name = _solve(prob, solver)
        Pv, Yv = np.asarray(P.value), np.asarray(Y.value)
    L = np.linalg.solve(Pv, Yv)
    k1 = np.array([L[2 * i, i] for i in range(3)])
    k2 = np.array([L[2 * i + 1, i] for i in range(3)])
    return ObserverLMISolution(Pv, Yv, k1, k2, prob.status), name


def solve_controller_lmi(alpha_bar: float, Lam: np.ndarray, q: float, gamma: float | None = None,
                         margin: float = 1e-6, solver: str | None = None) -> tuple[ControllerLMISolution, str]:
    """(32c)-(32d) (and (32a) in its corrected form) with the error weight (alpha_bar - gamma^2) S;
    ``gamma=None`` is (32a) as printed (weight alpha_bar P_bar). Minimise trace(P_bar); K = Y_bar P_bar^-1."""
    import cvxpy as cp

    A, B = double_integrator()
    P = cp.Variable((6, 6), symmetric=True)
    Y = cp.Variable((3, 6))
    Q = q * np.eye(3)
    X = P @ A.T + A @ P + B @ Y + Y.T @ B.T + alpha_bar * P
    C = -B @ (np.diag(Lam) @ B.T @ P + Y)
    cons = [P >> margin * np.eye(6)]
    S = None
    if gamma is None:
        M = alpha_bar * P
    else:
        if alpha_bar <= gamma**2:
            raise ValueError(f"(32b)/(32d) need alpha_bar > gamma^2, got {alpha_bar} <= {gamma**2}")
        S = cp.Variable((6, 6), symmetric=True)
        M = (alpha_bar - gamma**2) * S
        eye = np.eye(6)
        cons += [S >> margin * eye, _sym(cp.bmat([[-2 * P + S, eye], [eye, -eye]])) << -margin * np.eye(12)]
    z33, z36 = np.zeros((3, 3)), np.zeros((3, 6))
    lmi = cp.bmat([
        [X, B, C, B],
        [B.T, -np.eye(3), z36, z33],
        [C.T, z36.T, -M, z36.T],
        [B.T, z33, z36, -alpha_bar * Q],
    ])
    cons.append(_sym(lmi) << -margin * np.eye(18))
    prob = cp.Problem(cp.Minimize(cp.trace(P)), cons)
    name = _solve(prob, solver)
    Pv, Yv = np.asarray(P.value), np.asarray(Y.value)
    K = Yv @ np.linalg.inv(Pv)
    return ControllerLMISolution(Pv, Yv, K, None if S is None else np.asarray(S.value), prob.status), name


def synthesize(params: AEMParameters | None = None, solver: str | None = None, form: str = "as_eta",
               observer_objective: str = "max_logdet") -> AEMSynthesis:
    """Solve (31a), (31b), (32a,b), (32c,d); ``form`` is "as_eta" (corrected (32a)) or "printed"."""
    if form not in ("as_eta", "printed"):
        raise ValueError(f"form must be as_eta or printed, got {form!r}")
    p = params or AEMParameters()
    if p.alpha_bar_xi <= p.gamma_bar_xi**2:
        raise ValueError(f"(32b) needs alpha_bar_xi > gamma_bar_xi^2, got {p.alpha_bar_xi} <= {p.gamma_bar_xi**2}")
    obs_xi, name = solve_observer_lmi(p.gamma_xi, p.alpha_xi, p.q_xi, solver=solver, objective=observer_objective)
    obs_eta, _ = solve_observer_lmi(p.gamma_eta, p.alpha_eta, p.q_eta, solver=solver, objective=observer_objective)
    ctl_xi, _ = solve_controller_lmi(p.alpha_bar_xi, np.array(p.lambda_xi), p.q_xi,
                                     gamma=p.gamma_bar_xi if form == "as_eta" else None, solver=solver)
    ctl_eta, _ = solve_controller_lmi(p.alpha_bar_eta, np.array(p.lambda_eta), p.q_eta, gamma=p.gamma_eta,
                                      solver=solver)
    return AEMSynthesis(p, obs_xi, obs_eta, ctl_xi, ctl_eta, name, form)


def max_eig(M: np.ndarray) -> float:
    """Largest eigenvalue of the symmetric part of M."""
    return float(np.max(np.linalg.eigvalsh((M + M.T) / 2)))


def check(s: AEMSynthesis, tol: float = 1e-7) -> dict[str, float]:
    """Largest eigenvalue of each LMI's left-hand side (must be <= tol) and minus the smallest of each matrix
    that must be positive definite (must be < 0)."""
    p = s.params
    xi_weight = (p.alpha_bar_xi - p.gamma_bar_xi**2) * s.controller_xi.S if s.controller_xi.S is not None \
        else p.alpha_bar_xi * s.controller_xi.P_bar
    out = {
        "(31a)": max_eig(observer_lmi_matrix(s.observer_xi.P, s.observer_xi.Y, p.gamma_xi, p.alpha_xi,
                                             p.q_xi * np.eye(3))),
        "(31b)": max_eig(observer_lmi_matrix(s.observer_eta.P, s.observer_eta.Y, p.gamma_eta, p.alpha_eta,
                                             p.q_eta * np.eye(3))),
        "(32a)": max_eig(controller_lmi_matrix(s.controller_xi.P_bar, s.controller_xi.Y_bar, p.alpha_bar_xi,
                                               np.array(p.lambda_xi), p.q_xi * np.eye(3), xi_weight)),
        "(32c)": max_eig(controller_lmi_matrix(s.controller_eta.P_bar, s.controller_eta.Y_bar, p.alpha_bar_eta,
                                               np.array(p.lambda_eta), p.q_eta * np.eye(3),
                                               (p.alpha_bar_eta - p.gamma_eta**2) * s.controller_eta.S)),
        "(32d)": max_eig(coupling_lmi_matrix(s.controller_eta.P_bar, s.controller_eta.S)),
    }
    if s.controller_xi.S is not None:
        out["(32d) xi"] = max_eig(coupling_lmi_matrix(s.controller_xi.P_bar, s.controller_xi.S))
        out["S_xi>0"] = -float(np.min(np.linalg.eigvalsh(s.controller_xi.S)))
    for name, M in (("P_xi>0", s.observer_xi.P), ("P_eta>0", s.observer_eta.P),
                    ("P_bar_xi>0", s.controller_xi.P_bar), ("P_bar_eta>0", s.controller_eta.P_bar),
                    ("S_eta>0", s.controller_eta.S)):
        out[name] = -float(np.min(np.linalg.eigvalsh((M + M.T) / 2)))
    return out


THESIS_GAINS = {"K_xi1": 5.7372, "K_xi2": 20.1109, "K_eta1": 11.8497, "K_eta2": 67.9953}  # 2.4.4, printed


def _row(v: np.ndarray) -> str:
    return "[" + ", ".join(f"{x:.6g}" for x in v) + "]"


def config_text(s: AEMSynthesis) -> str:
    """A companion config (configs/companion/aem.toml) with the solved gains."""
    p = s.params
    kx, ke = s.controller_xi.K, s.controller_eta.K
    lines = [
        "# AEM (27) with GSTO observers (25): written by `qfc synth aem` from the LMIs (31), (32)",
        f"# (solver {s.solver}, (32a) form {s.form!r}; parameters: gamma_xi = {p.gamma_xi:g}, "
        f"gamma_eta = {p.gamma_eta:g}, alpha_xi = {p.alpha_xi:g},",
        f"# alpha_eta = {p.alpha_eta:g}, gamma_bar_xi = {p.gamma_bar_xi:g}, alpha_bar_xi = {p.alpha_bar_xi:g}, "
        f"alpha_bar_eta = {p.alpha_bar_eta:g}, Q_xi = {p.q_xi:g} I3, Q_eta = {p.q_eta:g} I3).",
        "# Rerun `qfc synth aem` to regenerate; edit the synthesis parameters, not these numbers.",
        "",
        "[vehicle]",
        'name = "qball2"',
        "",
        "[trajectory]",
        'type = "helix47"',
        "",
        "[observer]",
        'type = "gsto"',
        f"k1_xi = {_row(s.observer_xi.k1)}   # K^_xi1 (thesis: 5.7372)",
        f"k2_xi = {_row(s.observer_xi.k2)}   # K^_xi2 (thesis: 20.1109)",
        f"k1_eta = {_row(s.observer_eta.k1)}  # K^_eta1 (thesis: 11.8497)",
        f"k2_eta = {_row(s.observer_eta.k2)}  # K^_eta2 (thesis: 67.9953)",
        "",
        "[position_controller]",
        'type = "aem"',
        "# K_xi = Y_bar_xi P_bar_xi^-1 (3x6) acting on (x, y, z, x', y', z') errors",
        "K = [",
        *[f"    {_row(r)}," for r in kx],
        "]",
        "max_tilt_deg = 20.0",
        'reference_derivatives = "filter"',
        "reference_filter_bandwidth = 15.0",
        "",
        "[attitude_controller]",
        'type = "aem"',
        "# K_eta = Y_bar_eta P_bar_eta^-1 (3x6) acting on (phi, theta, psi, rates) errors",
        "K = [",
        *[f"    {_row(r)}," for r in ke],
        "]",
        "",
        "[allocation]",
        'type = "inverse_mixer"',
        "",
        "[actuators]",
        "rotor_bandwidth = 15.0   # as configs/companion/baseline.toml",
        "",
    ]
    return "\n".join(lines)


def report(s: AEMSynthesis) -> str:
    """The solved gains next to the thesis's printed ones, and the LMI check."""
    ours = {"K_xi1": s.observer_xi.k1, "K_xi2": s.observer_xi.k2, "K_eta1": s.observer_eta.k1,
            "K_eta2": s.observer_eta.k2}
    out = [f"AEM synthesis (solver {s.solver}, (32a) form {s.form})",
           f"{'observer gain':<14}{'ours (x / phi ... )':>32}{'thesis':>10}{'ratio':>8}"]
    for k, v in ours.items():
        out.append(f"{k:<14}{_row(v):>32}{THESIS_GAINS[k]:>10.4f}{v.mean() / THESIS_GAINS[k]:>8.3f}")
    for name, c in (("K_xi", s.controller_xi), ("K_eta", s.controller_eta)):
        A = np.zeros((6, 6))
        A[0:3, 3:6] = np.eye(3)
        A[3:6, :] = c.K
        poles = np.linalg.eigvals(A)
        out.append(f"{name} diagonal (position-like, rate-like) = ({np.diag(c.K[:, :3]).mean():.4f}, "
                   f"{np.diag(c.K[:, 3:]).mean():.4f}); closed-loop poles {np.unique(poles.round(3))}")
    out.append("LMI check (largest eigenvalue of each left-hand side, must be <= 0; -min eig of P > 0 terms):")
    out.extend(f"  {k:<12}{v:+.3e}" for k, v in check(s).items())
    return "\n".join(out)


def add_synth_parser(sub) -> None:
    """`qfc synth aem`: the CLI's arguments (qfc/cli.py calls this)."""
    p = sub.add_parser("synth", help="synthesize controller gains", description=(
        "Gain synthesis. `aem`: solve the LMIs (31), (32) of the AEM controller with GSTO observers (thesis "
        "2.4.3) with cvxpy and write the gains into a companion config."))
    ssub = p.add_subparsers(dest="synth", required=True, metavar="METHOD")
    q = ssub.add_parser("aem", help="AEM (27) + GSTO (25) gains from the LMIs (31), (32)", description=(
        "Solve (31a), (31b) (observer gains K^ = P^-1 Y) and (32a)-(32d) (controller gains K = Y_bar P_bar^-1, "
        "smallest attractive ellipsoid) with the thesis's 2.4.4 parameters unless given, print the gains next "
        "to the thesis's and the LMI check, and write a companion config."))
    d = AEMParameters()
    for name in ("gamma_xi", "gamma_eta", "alpha_xi", "alpha_eta", "gamma_bar_xi", "alpha_bar_xi",
                 "alpha_bar_eta", "q_xi", "q_eta"):
        q.add_argument("--" + name.replace("_", "-"), type=float, default=getattr(d, name),
                       help=f"default {getattr(d, name):g}")
    q.add_argument("--form", choices=("as_eta", "printed"), default="as_eta",
                   help="(32a) corrected like (32c) (default) or as printed (infeasible)")
    q.add_argument("--observer-objective", choices=OBSERVER_OBJECTIVES, default="max_logdet")
    q.add_argument("--solver", choices=("CLARABEL", "SCS"), help="default: Clarabel, else SCS")
    q.add_argument("--out", default="configs/companion/aem.toml",
                   help="companion config to write (default configs/companion/aem.toml); '-' prints it")


def run_synth(args) -> int:
    from dataclasses import replace

    names = ("gamma_xi", "gamma_eta", "alpha_xi", "alpha_eta", "gamma_bar_xi", "alpha_bar_xi", "alpha_bar_eta",
             "q_xi", "q_eta")
    params = replace(AEMParameters(), **{n: getattr(args, n) for n in names})
    try:
        s = synthesize(params, args.solver, args.form, args.observer_objective)
    except (RuntimeError, ValueError) as exc:
        print(f"qfc synth aem: {exc}")
        return 1
    print(report(s))
    text = config_text(s)
    if args.out == "-":
        print(text)
    else:
        from pathlib import Path

        Path(args.out).write_text(text)
        print(f"wrote {args.out}")
    return 0
