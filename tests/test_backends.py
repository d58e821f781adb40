"""numpy and torch run the same rules: on the same float64 states they must agree
bit for bit on every CageResult field; torch keeps the input's dtype and device."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch

from cageverify import runtime
from cageverify.spec import CageSpec

FIELDS = ("time_headway_s", "time_to_collision_s", "demand", "throttle", "brake", "action",
          "intervened", "fault")


def random_states(seed: int, n: int) -> tuple[np.ndarray, ...]:
    """Plausible highway states (PAPER.md: v_lead in [17, 40] m/s, a in [-1, 1])
    widened to cover reversing, contact and saturation."""
    rng = np.random.default_rng(seed)
    gap = rng.uniform(-5.0, 120.0, n)
    v_host = rng.uniform(-5.0, 45.0, n)
    v_lead = rng.uniform(12.0, 40.0, n)
    action = rng.uniform(-1.5, 1.5, n)
    return gap, v_host, v_lead, action


def corner_states() -> tuple[np.ndarray, ...]:
    """Hand-picked corners: contact, stopped host, constant and opening gaps,
    exact breakpoints of the paper's cages, tiny and huge values, non-finite inputs."""
    nan, inf = np.nan, np.inf
    rows = [
        # gap,   v_host, v_lead, action
        (20.0, 25.0, 25.0, 0.3),      # TH 0.8
        (16.0, 10.0, 10.0, 0.0),      # TH exactly 1.6 (breakpoint with a jump)
        (np.nextafter(16.0, inf), 10.0, 10.0, 0.0),
        (5.0, 10.0, 10.0, -0.2),      # TH exactly 0.5
        (10.0, 10.0, 6.0, 0.1),       # TTC 2.5
        (6.0, 10.0, 6.0, 0.1),        # TTC 1.5
        (0.0, 10.0, 20.0, 1.0),       # contact
        (-0.0, 0.0, 0.0, -1.0),
        (-3.0, -1.0, 5.0, 0.5),
        (10.0, 0.0, 5.0, 0.5),        # stopped host
        (10.0, -2.0, -6.0, 0.5),      # reversing host, closing
        (30.0, 20.0, 20.0, -0.0),     # constant gap
        (30.0, 20.0, 25.0, 0.7),      # opening gap
        (1e308, 1e-300, 0.0, 0.2),    # TH overflows to inf
        (5e-324, 1.0, 0.0, -0.5),     # subnormal gap
        (50.0, 30.0, 30.0 - 2**-40, 0.0),
        (50.0, 20.0, 20.0, 3.0),      # saturating actions
        (50.0, 20.0, 20.0, -7.0),
        (50.0, 20.0, 20.0, 1e300),
        (nan, 20.0, 20.0, 0.5),       # faults
        (20.0, inf, 20.0, 0.5),
        (20.0, 20.0, -inf, 0.5),
        (20.0, 20.0, 20.0, nan),
        (inf, inf, inf, inf),
        (-inf, nan, 0.0, -inf),
    ]
    return tuple(np.array(col, dtype=np.float64) for col in zip(*rows, strict=True))


@pytest.fixture(scope="module")
def states() -> tuple[np.ndarray, ...]:
    """Random states of three seeds, with the corners scattered through them.
    Length 3 * 1500 + corners: neither a multiple of any SIMD width nor of CHUNK."""
    parts = [random_states(seed, 1500) for seed in (0, 1, 2)]
    cols = [np.concatenate([p[i] for p in parts]) for i in range(4)]
    corners = corner_states()
    rng = np.random.default_rng(3)
    at = rng.choice(len(cols[0]), size=len(corners[0]), replace=False)
    for i in range(4):
        cols[i][at] = corners[i]
    # and every corner once more at the very end of the batch
    return tuple(np.concatenate([cols[i], corners[i]]) for i in range(4))


@pytest.fixture(scope="module")
def both(bundled: CageSpec, states: tuple[np.ndarray, ...]) -> tuple[runtime.CageResult, runtime.CageResult]:
    """The bundled spec evaluated on the same states by numpy and by torch (float64)."""
    r_np = runtime.evaluate(bundled, *states)
    r_t = runtime.evaluate(bundled, *(torch.from_numpy(x.copy()) for x in states))
    return r_np, r_t


def as_numpy(x: Any) -> np.ndarray:
    assert isinstance(x, torch.Tensor), type(x)
    return x.detach().cpu().numpy()


def bit_mismatch(a: np.ndarray, b: np.ndarray) -> str | None:
    """None when ``a`` and ``b`` are identical bit for bit; else a description."""
    if a.dtype != b.dtype or a.shape != b.shape:
        return f"dtype/shape {a.dtype}{a.shape} vs {b.dtype}{b.shape}"
    if a.dtype == np.bool_:
        bad = np.flatnonzero(a != b)
    else:
        bad = np.flatnonzero(a.view(np.uint64) != b.view(np.uint64))
    if bad.size == 0:
        return None
    only_zero_sign = bool(np.all((a[bad] == 0) & (b[bad] == 0)))
    return (f"{bad.size} samples differ (first at {bad[:5].tolist()}: {a[bad[:5]].tolist()} vs "
            f"{b[bad[:5]].tolist()}){' only in the sign of zero' if only_zero_sign else ''}")


@pytest.mark.parametrize("field", FIELDS)
def test_numpy_and_torch_agree_bit_for_bit(both: tuple[runtime.CageResult, runtime.CageResult],
                                           field: str) -> None:
    """Every field, every sample, every bit (NaN payloads and signs of zero included)."""
    r_np, r_t = both
    got = bit_mismatch(getattr(r_np, field), as_numpy(getattr(r_t, field)))
    assert got is None, f"{field}: {got}"


@pytest.mark.parametrize("cage", ["TH", "TTC"])
def test_cage_brakes_agree_bit_for_bit(both: tuple[runtime.CageResult, runtime.CageResult], cage: str) -> None:
    """Each cage's own demand agrees too."""
    r_np, r_t = both
    assert set(r_np.cage_brake) == set(r_t.cage_brake) == {"TH", "TTC"}
    got = bit_mismatch(r_np.cage_brake[cage], as_numpy(r_t.cage_brake[cage]))
    assert got is None, f"{cage}: {got}"


def test_batch_exercises_every_branch(both: tuple[runtime.CageResult, runtime.CageResult]) -> None:
    """The agreement above means something: the batch hits faults, interventions,
    pass-through, infinite metrics, contact and the jump at TH = 1.6."""
    r_np, _ = both
    assert r_np.fault.sum() >= 6
    assert r_np.intervened.sum() > 100 and (~r_np.intervened).sum() > 100
    assert np.isinf(r_np.time_headway_s).sum() > 50
    assert np.isinf(r_np.time_to_collision_s).sum() > 50
    assert (r_np.time_headway_s == 0).sum() > 20
    assert np.any(np.isclose(r_np.cage_brake["TH"], 0.2, rtol=0, atol=1e-15))


def test_signed_zero_pedals_agree(bundled: CageSpec) -> None:
    """An idle state (no demand) with a zero action (+0.0 or -0.0): numpy and torch
    give the same throttle, brake and action bits, at batch sizes 1, 5, 16 and 17.

    BUG (cageverify.rules.arbitrate via ops.TorchOps.maximum): throttle = max(a, 0)
    and b_pi = max(-a, 0) are taken with torch.maximum, whose result for
    max(-0.0, +0.0) depends on the lane (vectorised lanes give +0.0, the scalar
    tail gives -0.0), while numpy gives +0.0 everywhere: torch reports brake -0.0
    for a = +0.0 and throttle -0.0 for a = -0.0 in batches of fewer than 16
    samples and in the last n % 16 samples of larger ones.
    """
    problems = []
    for n in (1, 5, 16, 17):
        for action in (0.0, -0.0):
            args = [np.full(n, x) for x in (100.0, 20.0, 20.0, action)]
            r_np = runtime.evaluate(bundled, *args)
            r_t = runtime.evaluate(bundled, *(torch.from_numpy(a) for a in args))
            assert not r_np.intervened.any()
            for field in ("throttle", "brake", "action"):
                got = bit_mismatch(getattr(r_np, field), as_numpy(getattr(r_t, field)))
                if got is not None:
                    problems.append(f"n={n}, a={action!r}, {field}: {got}")
    assert not problems, "\n".join(problems)


@pytest.mark.parametrize("seed", [10, 11])
def test_float32_numpy_and_torch_agree(bundled: CageSpec, seed: int) -> None:
    """float32 inputs stay float32 on both backends and the commands agree in value
    (compared with ==, so the sign of zero is not at stake here)."""
    states = [x.astype(np.float32) for x in random_states(seed, 999)]
    r_np = runtime.evaluate(bundled, *states)
    r_t = runtime.evaluate(bundled, *(torch.from_numpy(x) for x in states))
    for field in FIELDS:
        a, b = getattr(r_np, field), as_numpy(getattr(r_t, field))
        assert a.dtype == b.dtype == (np.bool_ if field in ("intervened", "fault") else np.float32)
        assert np.array_equal(a, b, equal_nan=True), field


def test_torch_float32_keeps_dtype(bundled: CageSpec) -> None:
    """float32 tensors in give float32 tensors out (bool for the masks)."""
    x = torch.tensor([20.0, 0.0, 16.0, float("nan")], dtype=torch.float32)
    r = runtime.evaluate(bundled, x, torch.full((4,), 25.0), torch.full((4,), 25.0), torch.zeros(4))
    for field in FIELDS:
        v = getattr(r, field)
        assert isinstance(v, torch.Tensor), field
        assert v.dtype == (torch.bool if field in ("intervened", "fault") else torch.float32), field
    for v in r.cage_brake.values():
        assert v.dtype == torch.float32
    assert r.brake.tolist()[:2] == [pytest.approx(0.7, rel=1e-6), 1.0]


def test_torch_float64_default_for_int_tensors(bundled: CageSpec) -> None:
    """Integer tensors are evaluated in float64."""
    r = runtime.evaluate(bundled, torch.tensor([20]), torch.tensor([25]), torch.tensor([25]),
                         torch.tensor([0]))
    assert r.brake.dtype == torch.float64
    assert r.brake.item() == pytest.approx(0.7, rel=1e-15)


def _devices() -> list[str]:
    """CPU, the shape-only meta device, and CUDA when this machine has it."""
    return ["cpu", "meta"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.mark.parametrize("device", _devices())
def test_torch_results_stay_on_the_input_device(bundled: CageSpec, device: str) -> None:
    """Every result is a tensor on the input's device, of the input's shape."""
    dev = torch.device(device)
    xs = [torch.full((2, 3), v, dtype=torch.float64, device=dev) for v in (20.0, 25.0, 25.0, 0.3)]
    r = runtime.evaluate(bundled, *xs)
    values = [getattr(r, f) for f in FIELDS] + list(r.cage_brake.values())
    for v in values:
        assert isinstance(v, torch.Tensor)
        assert v.device.type == dev.type
        assert tuple(v.shape) == (2, 3)
    if device != "meta":
        assert torch.all(r.brake.cpu() == torch.tensor(0.7, dtype=torch.float64))


def test_numpy_matches_scalar_baseline_in_value(bundled: CageSpec) -> None:
    """The per-sample Python-float baseline computes the same commands as numpy."""
    gap, vh, vl, a = (x[:300] for x in random_states(5, 300))
    r = runtime.evaluate(bundled, gap, vh, vl, a)
    for i in range(300):
        ev = runtime.evaluate_scalar(bundled, float(gap[i]), float(vh[i]), float(vl[i]), float(a[i]))
        arb = ev.arbitration
        assert (arb.brake, arb.throttle, arb.action, arb.intervened) == (
            r.brake[i], r.throttle[i], r.action[i], r.intervened[i]), i
