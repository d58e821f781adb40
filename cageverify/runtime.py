"""The runtime arbiter: a spec's cages and arbitration, batched, on numpy or torch.

The arithmetic is :func:`cageverify.rules.evaluate`, the same function the
prover encodes in z3; this module only feeds it arrays and packs the result.

>>> from cageverify import runtime, spec
>>> cages = spec.resolve(None)                       # the paper's cages
>>> out = runtime.evaluate(cages, gap_m=[20.0], v_host_mps=[25.0],
...                        v_lead_mps=[25.0], action=[0.3])
>>> float(out.brake[0]), bool(out.intervened[0])    # TH = 0.8 s: the TH cage brakes
(0.7, True)
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import numpy as np

from cageverify import kernel, rules
from cageverify.ops import ExactOps, NumpyOps, ScalarOps, TorchOps, to_exact
from cageverify.spec import Cage, CageSpec, Metric

#: samples per numpy chunk: small enough that the temporaries stay in cache
CHUNK = 8192
#: from this batch size on, "auto" uses the compiled kernel (its first load costs
#: ~0.1 s from the disk cache, a few seconds to compile)
COMPILED_MIN_BATCH = 50_000


@dataclass(frozen=True)
class CageResult:
    """Per-sample outputs, all arrays (or tensors) of the input's shape.

    ``time_headway_s`` and ``time_to_collision_s`` hold ``inf`` where the metric
    is infinite and whatever the fault left where ``fault`` holds.
    """

    time_headway_s: Any
    time_to_collision_s: Any
    cage_brake: dict[str, Any]  # each cage's demand, in brake units [0, 1]
    demand: Any  # the largest demand
    throttle: Any  # applied gas [0, 1]
    brake: Any  # applied brake [0, 1]
    action: Any  # applied command, policy convention: throttle - brake, in [-1, 1]
    intervened: Any  # bool: the cage overrode the policy
    fault: Any  # bool: a non-finite input; full braking applied


def _is_torch(x: Any) -> bool:
    mod = type(x).__module__
    return mod.startswith("torch")


def evaluate(spec: CageSpec, gap_m: Any, v_host_mps: Any, v_lead_mps: Any, action: Any, *,
             backend: str = "auto") -> CageResult:
    """Evaluate the spec on a batch. Torch tensors in give torch tensors out
    (same dtype and device); anything else is taken as numpy (float64 unless
    the inputs are already a float array of another width).

    ``backend`` for numpy inputs: ``"numpy"`` (array operations, in chunks),
    ``"compiled"`` (the kernel generated from the same rules, float64 only),
    or ``"auto"``: compiled for float64 batches of at least
    :data:`COMPILED_MIN_BATCH` samples when numba is available, else numpy.
    Both give bit-identical results.
    """
    if backend not in {"auto", "numpy", "compiled"}:
        raise ValueError(f"unknown backend {backend!r}")
    if _is_torch(gap_m):
        return _evaluate_torch(spec, gap_m, v_host_mps, v_lead_mps, action)
    return _evaluate_numpy(spec, gap_m, v_host_mps, v_lead_mps, action, backend)


def _float_arrays(*xs: Any) -> tuple[np.ndarray, ...]:
    arrs = [np.asarray(x) for x in xs]
    dtype = np.result_type(*[a.dtype if a.dtype.kind == "f" else np.float64 for a in arrs])
    arrs = [a.astype(dtype, copy=False) for a in arrs]
    return tuple(np.broadcast_arrays(*arrs))


def _evaluate_numpy(spec: CageSpec, gap: Any, vh: Any, vl: Any, act: Any, backend: str) -> CageResult:
    gap, vh, vl, act = _float_arrays(gap, vh, vl, act)
    shape = gap.shape
    flat = [np.ascontiguousarray(x).reshape(-1) for x in (gap, vh, vl, act)]
    n = flat[0].size
    dtype = flat[0].dtype
    use_kernel = backend == "compiled" or (
        backend == "auto" and n >= COMPILED_MIN_BATCH and kernel.available())
    if use_kernel:
        if dtype != np.float64:
            raise ValueError(f"the compiled backend computes in float64, not {dtype}")
        return _evaluate_compiled(spec, flat, shape)
    ops = NumpyOps(dtype)
    names = [c.name for c in spec.cages]
    out_f = {k: np.empty(n, dtype) for k in ("th", "ttc", "demand", "throttle", "brake", "action")}
    out_b = {k: np.empty(n, bool) for k in ("intervened", "fault")}
    out_c = {name: np.empty(n, dtype) for name in names}
    with np.errstate(all="ignore"):  # inf/NaN arithmetic on masked-out lanes is expected
        for lo in range(0, n, CHUNK):
            hi = min(lo + CHUNK, n)
            g, v, w, a = (x[lo:hi] for x in flat)
            ev = rules.evaluate(ops, spec, g, v, w, a)
            th = ev.metrics[Metric.TIME_HEADWAY]
            ttc = ev.metrics[Metric.TIME_TO_COLLISION]
            out_f["th"][lo:hi] = np.where(th.infinite, np.inf, th.value)
            out_f["ttc"][lo:hi] = np.where(ttc.infinite, np.inf, ttc.value)
            arb = ev.arbitration
            out_f["demand"][lo:hi] = arb.demand
            out_f["throttle"][lo:hi] = arb.throttle
            out_f["brake"][lo:hi] = arb.brake
            out_f["action"][lo:hi] = arb.action
            out_b["intervened"][lo:hi] = arb.intervened
            out_b["fault"][lo:hi] = ev.fault
            for name in names:
                out_c[name][lo:hi] = ev.cage_brakes[name]

    def r(x: np.ndarray) -> np.ndarray:
        return x.reshape(shape)

    return CageResult(
        time_headway_s=r(out_f["th"]), time_to_collision_s=r(out_f["ttc"]),
        cage_brake={k: r(v) for k, v in out_c.items()},
        demand=r(out_f["demand"]), throttle=r(out_f["throttle"]), brake=r(out_f["brake"]),
        action=r(out_f["action"]), intervened=r(out_b["intervened"]), fault=r(out_b["fault"]),
    )


def _packed(ops: Any, spec: CageSpec, gap: Any, vh: Any, vl: Any, act: Any) -> list[Any]:
    """The CageResult fields in :func:`_field_order`, as one flat list (for the kernel)."""
    ev = rules.evaluate(ops, spec, gap, vh, vl, act)
    th = ev.metrics[Metric.TIME_HEADWAY]
    ttc = ev.metrics[Metric.TIME_TO_COLLISION]
    arb = ev.arbitration
    inf = ops.posinf()
    return [ops.where(th.infinite, inf, th.value), ops.where(ttc.infinite, inf, ttc.value),
            *[ev.cage_brakes[c.name] for c in spec.cages],
            arb.demand, arb.throttle, arb.brake, arb.action, arb.intervened, ev.fault]


_KERNELS: dict[tuple[str, tuple[Any, ...]], Any] = {}


def _kernel_for(spec: CageSpec) -> Any:
    key = (spec.sha256, spec.cages)
    fn = _KERNELS.get(key)
    if fn is None:
        ops, outs = kernel.trace(lambda o, *xs: _packed(o, spec, *xs), 4)
        fn = kernel.compile_source(kernel.generate_source(ops, outs))
        _KERNELS[key] = fn
    return fn


def _evaluate_compiled(spec: CageSpec, flat: list[np.ndarray], shape: tuple[int, ...]) -> CageResult:
    # numba compiles a separate specialisation for read-only arrays (e.g. zero-copy
    # Arrow columns); a copy is cheaper than that compilation
    flat = [x if x.flags.writeable else x.copy() for x in flat]
    n = flat[0].size
    names = [c.name for c in spec.cages]
    floats = [np.empty(n) for _ in range(2 + len(names) + 4)]
    bools = [np.empty(n, bool) for _ in range(2)]
    _kernel_for(spec)(*flat, *floats, *bools)
    th, ttc, *rest = (x.reshape(shape) for x in floats)
    cages, (demand, throttle, brake, action) = rest[:len(names)], rest[len(names):]
    intervened, fault = (x.reshape(shape) for x in bools)
    return CageResult(time_headway_s=th, time_to_collision_s=ttc, cage_brake=dict(zip(names, cages, strict=True)),
                  demand=demand, throttle=throttle, brake=brake, action=action,
                  intervened=intervened, fault=fault)


def _evaluate_torch(spec: CageSpec, gap: Any, vh: Any, vl: Any, act: Any) -> CageResult:
    import torch

    ref = gap
    dtype = ref.dtype if ref.is_floating_point() else torch.float64
    xs = [torch.as_tensor(x, dtype=dtype, device=ref.device) for x in (gap, vh, vl, act)]
    gap, vh, vl, act = torch.broadcast_tensors(*xs)
    ops = TorchOps(dtype, ref.device)
    ev = rules.evaluate(ops, spec, gap, vh, vl, act)
    inf = torch.tensor(float("inf"), dtype=dtype, device=ref.device)
    th = ev.metrics[Metric.TIME_HEADWAY]
    ttc = ev.metrics[Metric.TIME_TO_COLLISION]
    arb = ev.arbitration
    return CageResult(
        time_headway_s=torch.where(th.infinite, inf, th.value),
        time_to_collision_s=torch.where(ttc.infinite, inf, ttc.value),
        cage_brake=dict(ev.cage_brakes), demand=arb.demand, throttle=arb.throttle,
        brake=arb.brake, action=arb.action, intervened=arb.intervened, fault=ev.fault,
    )


# ------------------------------------------------------------ single samples


def evaluate_exact(spec: CageSpec, gap_m: object, v_host_mps: object, v_lead_mps: object,
                   action: object) -> rules.Evaluation[Any, bool]:
    """One sample in exact rational arithmetic (floats are converted exactly)."""
    g, v, w, a = (to_exact(x) for x in (gap_m, v_host_mps, v_lead_mps, action))
    return rules.evaluate(ExactOps(), spec, g, v, w, a)


def evaluate_scalar(spec: CageSpec, gap_m: float, v_host_mps: float, v_lead_mps: float,
                    action: float) -> rules.Evaluation[Any, bool]:
    """One sample in plain Python floats: the per-sample baseline."""
    return rules.evaluate(ScalarOps(), spec, gap_m, v_host_mps, v_lead_mps, action)


def cage_curve(cage: Cage, metric: Any, *, closed_right: bool = True) -> np.ndarray:
    """A cage's brake over an array of finite metric values (numpy, float64)."""
    m = np.asarray(metric, dtype=np.float64)
    ops = NumpyOps(np.float64)
    with np.errstate(all="ignore"):
        mv = rules.MetricValue(m, np.zeros(m.shape, bool))
        out = rules.segment_brake(ops, cage, mv, closed_right=closed_right)
    return np.asarray(np.broadcast_to(out, m.shape), dtype=np.float64)


def cage_value_exact(cage: Cage, metric: Fraction | None, *, closed_right: bool = True) -> Fraction:
    """A cage's brake at an exact metric value; ``None`` means +inf."""
    mv = rules.MetricValue(metric if metric is not None else Fraction(0), metric is None)
    out = rules.segment_brake(ExactOps(), cage, mv, closed_right=closed_right)
    return Fraction(out)
