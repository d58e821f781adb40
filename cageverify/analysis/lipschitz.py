"""Certified Lipschitz bounds of a trained actor's feed-forward part (LipSDP-Neuron).

Per actor three numbers: the LipSDP bound (Fazlyab et al. 2019, per-neuron multipliers),
certified by re-deriving rho from the solver's multipliers and a rigorous floating-point
Cholesky proof of the LMI (never the solver's word), the naive product of spectral norms,
and a sampled lower bound. What is bounded (the shallow actor whole, the deep actor's
ReLU features only) and why the certificate holds: docs/lipschitz.md.
"""

from __future__ import annotations

import copy
import json
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cvxpy as cp
import numpy as np
import torch
from torch import nn

from cageverify.errors import CageverifyError, InputError
from cageverify.train.export import load_policy
from cageverify.train.nets import OBS_SCALE, Actor

log = logging.getLogger(__name__)

_UNIT_ROUNDOFF = 2.0**-53  # unit roundoff of binary64
DEFAULT_SAMPLES = 10_000
DEFAULT_SEED = 0
DEFAULT_MARGIN = 1e-3  # hidden block of X kept >= margin I, in the normalised units
DEFAULT_EPS = 1e-4  # SCS tolerance


class LipschitzError(InputError):
    """Bad input to the Lipschitz analysis (a network or options)."""


class LipschitzSolverError(CageverifyError):
    """The SDP solver did not reach an optimal solution."""


@dataclass(frozen=True)
class ReluNetwork:
    """f(x) = W_l relu(W_{l-1} ... relu(W_0 x + b_0) ... + b_{l-1}) (+ b_l): ``weights[-1]`` is W_l.

    Biases are irrelevant to the Lipschitz constant and not stored.
    """

    weights: tuple[np.ndarray, ...]

    def __post_init__(self) -> None:
        ws = tuple(np.array(w, dtype=np.float64) for w in self.weights)
        if len(ws) < 2:
            raise LipschitzError("network", "weights", "need at least one hidden layer and an output layer")
        for i, w in enumerate(ws):
            if w.ndim != 2 or 0 in w.shape:
                raise LipschitzError("network", f"weights[{i}]", f"must be a non-empty matrix, got shape {w.shape}")
            if not np.all(np.isfinite(w)):
                raise LipschitzError("network", f"weights[{i}]", "must be finite")
            if i and w.shape[1] != ws[i - 1].shape[0]:
                raise LipschitzError("network", f"weights[{i}]",
                                     f"takes {w.shape[1]} inputs but layer {i - 1} has {ws[i - 1].shape[0]} outputs")
        object.__setattr__(self, "weights", ws)

    @property
    def hidden(self) -> tuple[np.ndarray, ...]:
        return self.weights[:-1]

    @property
    def output(self) -> np.ndarray:
        return self.weights[-1]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(N, n_in) -> (N, n_out) in float64, biases zero (for sampling and tests)."""
        h = x
        for w in self.hidden:
            h = torch.relu(h @ torch.from_numpy(w).T)
        out: torch.Tensor = h @ torch.from_numpy(self.output).T
        return out


# ---------------------------------------------------------------- the SDP


def _lmi_blocks(ws: Sequence[np.ndarray]) -> tuple[list[int], np.ndarray]:
    sizes = [ws[0].shape[1]] + [w.shape[0] for w in ws[:-1]]
    return sizes, np.cumsum([0, *sizes])


def x_matrix(ws: Sequence[np.ndarray], rho: float, lams: Sequence[np.ndarray]) -> np.ndarray:
    """X = -M(rho, diag(lambda)) of (LipSDP), in float64."""
    sizes, off = _lmi_blocks(ws)
    n = int(off[-1])
    x = np.zeros((n, n))
    x[: sizes[0], : sizes[0]] = rho * np.eye(sizes[0])
    for k in range(1, len(sizes)):
        lam = np.asarray(lams[k - 1], dtype=np.float64)
        c = ws[k - 1].T * lam[None, :]  # W_{k-1}^T T_k
        x[off[k - 1]:off[k], off[k]:off[k + 1]] = -c
        x[off[k]:off[k + 1], off[k - 1]:off[k]] = -c.T
        d = np.diag(2 * lam)
        if k == len(sizes) - 1:
            d = d - ws[-1].T @ ws[-1]
        x[off[k]:off[k + 1], off[k]:off[k + 1]] = d
    return x


def verified_positive_definite(x: np.ndarray, abs_error: float = 0.0) -> bool:
    """True only if every symmetric X with ||X - x||_2 <= abs_error is positive definite.

    Proof sketch: let A = fl(x - c I). If Cholesky of A runs to completion, the
    computed factor R satisfies R^T R = A + dA with |dA| <= g |R^T||R|,
    g = gamma_{n+1} (Higham, Thm 10.3, any order of the inner products), and
    ||r_j||^2 <= a_jj / (1 - g), so ||dA||_2 <= g / (1 - g) tr(A) and
    lambda_min(A) >= -g / (1 - g) tr(A). With |A - (x - cI)| <= u |x_ii - c| on the
    diagonal, lambda_min(X) >= c - g/(1-g) tr(A) - u max|x_ii - c| - abs_error,
    which is > 0 for the c below (twice what is needed, plus an underflow guard).
    """
    x = np.asarray(x, dtype=np.float64)
    n = x.shape[0]
    if x.shape != (n, n) or not np.all(np.isfinite(x)) or not np.array_equal(x, x.T):
        return False
    diag = np.diag(x)
    if np.any(diag <= 0):
        return False
    g = (n + 1) * _UNIT_ROUNDOFF / (1 - (n + 1) * _UNIT_ROUNDOFF)
    trace = math.fsum(diag.tolist()) * (1 + 4 * _UNIT_ROUNDOFF)
    need = g / (1 - g) * trace * (1 + 4 * _UNIT_ROUNDOFF) + _UNIT_ROUNDOFF * float(diag.max()) + abs_error
    c = 2 * need + n * n * 2.0**-1000
    a = x.copy()
    a[np.diag_indices(n)] = diag - c
    r = np.zeros((n, n))
    for j in range(n):  # plain column Cholesky (inner products in any order are covered)
        s = a[j, j] - float(np.dot(r[:j, j], r[:j, j]))
        if not s > 0:
            return False
        r[j, j] = math.sqrt(s)
        if j + 1 < n:
            r[j, j + 1:] = (a[j, j + 1:] - r[:j, j] @ r[:j, j + 1:]) / r[j, j]
    return bool(np.all(np.isfinite(r)))


def _forming_error(ws: Sequence[np.ndarray], x: np.ndarray) -> float:
    """A bound on ||X_exact - X||_2 from forming X in float64 (and from weights that
    were themselves rounded once, like W_0 / OBS_SCALE): each entry is a product of
    at most three roundings, or the rows of W_l^T W_l summed."""
    m = ws[-1].shape[0]
    gm = (m + 2) * _UNIT_ROUNDOFF / (1 - (m + 2) * _UNIT_ROUNDOFF)
    wl = np.abs(ws[-1])
    return 4 * _UNIT_ROUNDOFF * float(np.linalg.norm(x)) + 2 * gm * float(np.linalg.norm(wl.T @ wl))


@dataclass(frozen=True)
class LipSdpResult:
    #: certified upper bound of the constant, or None if the certificate failed
    bound: float | None
    #: sqrt(rho) as the solver reported it (not certified)
    solver_bound: float
    solver: str
    status: str
    solve_seconds: float
    certify_seconds: float
    relative_slack: float | None  # rho_cert / rho* - 1 that the verification needed
    reason: str | None = None  # why no certificate, when bound is None
    iterations: int | None = None

    def to_json(self) -> dict[str, Any]:
        return {"bound": self.bound, "solver_bound": self.solver_bound, "solver": self.solver,
                "status": self.status, "solve_seconds": round(self.solve_seconds, 3),
                "certify_seconds": round(self.certify_seconds, 3), "relative_slack": self.relative_slack,
                "reason": self.reason, "iterations": self.iterations}


def _pow2_near(x: float) -> float:
    return 1.0 if x <= 0 or not math.isfinite(x) else 2.0 ** round(math.log2(x))


def lipsdp(net: ReluNetwork, *, solver: str = "SCS", eps: float = DEFAULT_EPS,
           margin: float = DEFAULT_MARGIN, max_iters: int = 100_000) -> LipSdpResult:
    """LipSDP-Neuron for ``net``, solved with cvxpy and certified (module docstring)."""
    if solver not in cp.installed_solvers():
        raise LipschitzError("lipsdp", "solver",
                             f"{solver!r} is not installed (installed: {', '.join(cp.installed_solvers())})")
    if not (eps > 0 and margin >= 0):
        raise LipschitzError("lipsdp", "eps", "eps must be > 0 and margin >= 0")
    scales = [_pow2_near(float(np.linalg.norm(w, 2))) for w in net.weights]
    ws = [w / s for w, s in zip(net.weights, scales, strict=True)]  # exact: powers of two
    scale = math.prod(scales)
    sizes, _ = _lmi_blocks(ws)
    n_in, n_layers = sizes[0], len(sizes)

    # variables
    lams = [cp.Variable(h, nonneg=True, name=f"lambda_{k + 1}") for k, h in enumerate(sizes[1:])]
    rho = cp.Variable(nonneg=True, name="rho")
    # constraint: X(rho, lambda) = -M >= margin on the hidden block (block tridiagonal, as in x_matrix)
    blocks: list[list[Any]] = [[np.zeros((sizes[i], sizes[j])) for j in range(n_layers)]
                               for i in range(n_layers)]
    blocks[0][0] = rho * np.eye(n_in)
    for k in range(1, n_layers):
        c = ws[k - 1].T @ cp.diag(lams[k - 1])
        blocks[k - 1][k], blocks[k][k - 1] = -c, -c.T
        d = 2 * cp.diag(lams[k - 1]) - margin * np.eye(sizes[k])
        if k == n_layers - 1:
            d = d - ws[-1].T @ ws[-1]
        blocks[k][k] = d
    x_expr = cp.bmat(blocks)
    constraints = [(x_expr + x_expr.T) / 2 >> 0]
    # objective, problem, solve
    problem = cp.Problem(cp.Minimize(rho), constraints)
    opts: dict[str, Any] = {"eps_abs": eps, "eps_rel": eps, "max_iters": max_iters} if solver == "SCS" else {}
    t0 = time.perf_counter()
    try:
        problem.solve(solver=solver, **opts)
    except cp.error.SolverError as err:
        raise LipschitzSolverError(f"lipsdp: solver {solver} failed: {err}") from None
    solve_s = time.perf_counter() - t0
    iters = getattr(problem.solver_stats, "num_iters", None)
    # read back, after checking the status
    if problem.status != cp.OPTIMAL:
        raise LipschitzSolverError(f"lipsdp: solver {solver} ended with status {problem.status!r}, not optimal")
    if rho.value is None or any(lv.value is None for lv in lams):
        raise LipschitzSolverError(f"lipsdp: solver {solver} reported optimal but returned no values")
    solver_bound = math.sqrt(max(float(np.asarray(rho.value)), 0.0)) * scale

    t1 = time.perf_counter()
    lam_hat = [np.maximum(np.asarray(lv.value, dtype=np.float64), 0.0) for lv in lams]
    bound, slack, reason = _certify(ws, lam_hat)
    cert_s = time.perf_counter() - t1
    return LipSdpResult(None if bound is None else _round_up(bound * scale), solver_bound, solver,
                        str(problem.status), solve_s, cert_s, slack, reason,
                        None if iters is None else int(iters))


def _round_up(x: float) -> float:
    return math.nextafter(x, math.inf)


def _certify(ws: Sequence[np.ndarray], lams: Sequence[np.ndarray]) -> tuple[float | None, float | None, str | None]:
    """(sqrt(rho) for a verified rho, the slack used, None) or (None, None, why not)."""
    n_in = ws[0].shape[1]
    x0 = x_matrix(ws, 0.0, lams)
    x22, x12 = x0[n_in:, n_in:], x0[:n_in, n_in:]
    if np.linalg.eigvalsh(x22).min() <= 0:
        return None, None, "the solver's multipliers leave the hidden block of -M singular or indefinite"
    schur = x12 @ np.linalg.solve(x22, x12.T)
    rho_star = max(float(np.linalg.eigvalsh((schur + schur.T) / 2).max()), 0.0)
    for slack in (1e-9, 1e-7, 1e-5, 1e-3):
        rho_c = rho_star * (1 + slack) + slack * 1e-3
        x = x_matrix(ws, rho_c, lams)
        if verified_positive_definite(x, _forming_error(ws, x)):
            return _round_up(math.sqrt(rho_c)), slack, None
    return None, None, "could not verify -M(rho, lambda) > 0 within a relative slack of 1e-3"


def naive_bound(net: ReluNetwork) -> float:
    """Product of the layers' spectral norms (float64 SVD)."""
    return math.prod(float(np.linalg.norm(w, 2)) for w in net.weights)


def sampled_lower_bound(fn: Callable[[torch.Tensor], torch.Tensor], low: Sequence[float],
                        high: Sequence[float], *, samples: int = DEFAULT_SAMPLES,
                        seed: int = DEFAULT_SEED) -> float:
    """max over seeded uniform samples in the box of the local constant ||J_fn(x)||_2 (autograd).

    ``fn`` maps a batch (N, n_in) to (N, ...) row by row (as a feed-forward network does).
    """
    lo = torch.tensor(list(low), dtype=torch.float64)
    hi = torch.tensor(list(high), dtype=torch.float64)
    if lo.shape != hi.shape or lo.ndim != 1 or bool(torch.any(hi < lo)):
        raise LipschitzError("sampling", "box", "low and high must be vectors of one length with low <= high")
    if samples < 1:
        raise LipschitzError("sampling", "samples", "must be at least 1")
    gen = torch.Generator().manual_seed(seed)
    x = lo + (hi - lo) * torch.rand(samples, lo.numel(), generator=gen, dtype=torch.float64)
    best = 0.0
    for chunk in torch.split(x, 4096):
        # fn acts row by row, so a batched forward-mode product with e_i gives column i of
        # every row's Jacobian at once (torch.func.jvp: autograd, forward mode)
        cols = []
        for i in range(lo.numel()):
            tangent = torch.zeros_like(chunk)
            tangent[:, i] = 1.0
            col = torch.func.jvp(fn, (chunk,), (tangent,))[1]
            cols.append(col.detach().reshape(chunk.shape[0], -1))
        jac = torch.stack(cols, dim=-1)  # (N, n_out, n_in)
        gram = jac.transpose(1, 2) @ jac  # (N, n_in, n_in): sigma_max(J)^2 = lambda_max(J^T J)
        norms = torch.linalg.eigvalsh(gram)[:, -1].clamp_min(0.0).sqrt()
        best = max(best, float(norms.max()))
    return best


# ---------------------------------------------------------------- actors


def _linears(seq: nn.Sequential) -> list[nn.Linear]:
    return [m for m in seq if isinstance(m, nn.Linear)]


def actor_network(actor: Actor) -> tuple[ReluNetwork, Callable[[torch.Tensor], torch.Tensor], str]:
    """The feed-forward map bounded for an actor, as weights and as torch code (float64).

    Returns (network, the same map built from the actor's own modules, a description).
    """
    scale = np.asarray(OBS_SCALE, dtype=np.float64)
    lins = _linears(actor.ff)
    ws = [lin.weight.detach().double().cpu().numpy() for lin in lins]
    ws[0] = ws[0] / scale[None, :]  # the observation scaling is part of the map
    twin = copy.deepcopy(actor).double().eval()
    twin.requires_grad_(False)  # gradients with respect to the input only
    obs_scale = twin.obs_scale
    if actor.lstm is None:
        ws.append(actor.head.weight.detach().double().cpu().numpy())
        desc = ("raw observation -> action before tanh (whole shallow actor; tanh is 1-Lipschitz, "
                "so the action has the same bound)")

        def fn(x: torch.Tensor) -> torch.Tensor:
            out: torch.Tensor = twin.head(twin.ff(x / obs_scale))
            return out
    else:
        ws.append(np.eye(ws[-1].shape[0]))
        desc = ("raw observation -> the 50 features of the 3 feed-forward ReLU layers, per step "
                "(the LSTM and the head are NOT covered)")

        def fn(x: torch.Tensor) -> torch.Tensor:
            out: torch.Tensor = twin.ff(x / obs_scale)
            return out
    return ReluNetwork(tuple(ws)), fn, desc


def observation_box() -> tuple[list[float], list[float]]:
    """The simulator's observation space, the box the sampled lower bound draws from."""
    from cageverify.sim.vector import OBS_HIGH, OBS_LOW

    return [float(v) for v in OBS_LOW], [float(v) for v in OBS_HIGH]


def lipschitz_report(policy_folder: str | Path, *, samples: int = DEFAULT_SAMPLES, seed: int = DEFAULT_SEED,
                     solver: str = "SCS", eps: float = DEFAULT_EPS, margin: float = DEFAULT_MARGIN) -> dict[str, Any]:
    """LipSDP, naive and sampled constants of a policy's feed-forward part (JSON-ready)."""
    folder = Path(policy_folder)
    policy = load_policy(folder)
    with torch.no_grad():
        net, fn, desc = actor_network(policy.actor)
    low, high = observation_box()
    t0 = time.perf_counter()
    sampled = sampled_lower_bound(fn, low, high, samples=samples, seed=seed)
    sample_s = time.perf_counter() - t0
    sdp = lipsdp(net, solver=solver, eps=eps, margin=margin)
    naive = naive_bound(net)
    card = policy.card
    return {
        "policy": str(folder), "name": card.get("name"), "architecture": card["architecture"],
        "weights_sha256": card["weights_sha256"],
        "map": desc, "norm": "l2", "input": "raw observation [v m/s, v_dot m/s^2, v_rel m/s, TH s], "
        f"divided by OBS_SCALE {list(OBS_SCALE)} inside the map",
        "covered": "whole actor" if policy.actor.lstm is None else "feed-forward layers only (LSTM not covered)",
        "layers": [list(w.shape) for w in net.weights],
        "layer_spectral_norms": [float(np.linalg.norm(w, 2)) for w in net.weights],
        "lipsdp": sdp.bound, "lipsdp_certified": sdp.bound is not None, "lipsdp_detail": sdp.to_json(),
        "naive": naive, "sampled": sampled,
        "sampled_detail": {"samples": samples, "seed": seed, "box_low": low, "box_high": high,
                           "seconds": round(sample_s, 3)},
        "ordering_ok": bool(sdp.bound is None or sampled <= sdp.bound <= naive * (1 + 1e-6)),
    }


def render(reports: dict[str, Any] | Sequence[dict[str, Any]]) -> str:
    """Plain-text table of one or more :func:`lipschitz_report` results."""
    rows_in = [reports] if isinstance(reports, dict) else list(reports)
    rows = [("policy", "covers", "sampled", "LipSDP (certified)", "naive", "LipSDP/naive", "solve s")]
    for r in rows_in:
        lip = r["lipsdp"]
        d = r["lipsdp_detail"]
        rows.append((str(r.get("name") or r["policy"]), "actor pre-tanh" if r["covered"] == "whole actor" else "FF only",
                     f"{r['sampled']:.4f}", "not certified" if lip is None else f"{lip:.4f}", f"{r['naive']:.4f}",
                     "-" if lip is None else f"{lip / r['naive']:.3f}",
                     f"{d['solve_seconds']:.1f} ({d['solver']})"))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(widths[i]) for i, c in enumerate(row)).rstrip() for row in rows]
    notes = ["l2 norm, from the raw observation (OBS_SCALE inside the map); shallow: action before tanh "
             "(tanh is 1-Lipschitz); deep: the 3 feed-forward layers' features only, the LSTM is not covered."]
    if rows_in:
        s = rows_in[0]["sampled_detail"]
        notes.append(f"sampled: max local constant over {s['samples']} seeded (seed {s['seed']}) uniform "
                     f"observations in the simulator's observation box.")
    return "\n".join(lines + notes) + "\n"


def write_json(reports: Sequence[dict[str, Any]], path: str | Path) -> None:
    from cageverify.io import atomic_write_text

    atomic_write_text(path, json.dumps(list(reports), indent=2) + "\n")


__all__ = [
    "LipSdpResult", "LipschitzError", "LipschitzSolverError", "ReluNetwork", "actor_network",
    "lipschitz_report", "lipsdp", "naive_bound", "observation_box", "render", "sampled_lower_bound",
    "verified_positive_definite", "write_json", "x_matrix",
]
