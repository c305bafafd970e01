"""Robustness: hand-computed values, the 0 boundary, batching, errors, and agreement with the reference."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from tltl_bench.logic import ast, parse
from tltl_bench.logic.errors import SpecError
from tltl_bench.logic.reference import robustness_direct
from tltl_bench.logic.robustness import (
    RHO_MAX,
    batch_robustness,
    robustness,
    robustness_signal,
    satisfies,
)

from strategies import formulas, traces

A = [1.0, -2.0, 3.0, -0.5]
B = [-1.0, 0.5, -3.0, 2.0]
TRACE = {"a": A, "b": B}


def rho(text: str, trace=TRACE) -> float:
    return robustness(parse(text), trace)


def signal(text: str, trace=TRACE) -> list[float]:
    return robustness_signal(parse(text), trace).tolist()


# -- hand-computed values --------------------------------------------------------------------------


def test_paper_example_eventually_lt4():
    # ρ(s_{0:3}, F(s < 4)) = max(4 − s_0, 4 − s_1, 4 − s_2), with predicate lt4 = 4 − s_t.
    s = [6.0, 5.0, 4.5]
    lt4 = [4.0 - x for x in s]
    assert rho("F lt4", {"lt4": lt4}) == max(4 - s[0], 4 - s[1], 4 - s[2]) == -0.5
    s = [6.0, 3.0, 4.5]
    assert rho("F lt4", {"lt4": [4.0 - x for x in s]}) == 1.0


def test_constants_and_atoms():
    assert rho("true") == RHO_MAX
    assert rho("false") == -RHO_MAX
    assert signal("a") == A
    assert signal("!a") == [-x for x in A]


def test_boolean_connectives():
    assert signal("a & b") == [-1.0, -2.0, -3.0, -0.5]
    assert signal("a | b") == [1.0, 0.5, 3.0, 2.0]
    assert signal("a -> b") == [-1.0, 2.0, -3.0, 2.0]  # max(−a, b)
    assert signal("a -> b") == signal("!a | b")


def test_next_is_strong():
    assert signal("X a") == [-2.0, 3.0, -0.5, -RHO_MAX]
    # At the last step even X true is false.
    assert signal("X true") == [RHO_MAX, RHO_MAX, RHO_MAX, -RHO_MAX]
    assert rho("X true", {"a": [1.0]}) == -RHO_MAX
    assert not satisfies(parse("X true"), {"a": [1.0]})
    assert signal("X X a") == [3.0, -0.5, -RHO_MAX, -RHO_MAX]
    # Strong next is not self-dual: !X!a is the weak next, true at the end.
    assert signal("!X !a") == [-2.0, 3.0, -0.5, RHO_MAX]


def test_eventually_and_always_include_the_current_step():
    assert signal("F a") == [3.0, 3.0, 3.0, -0.5]
    assert signal("G a") == [-2.0, -2.0, -0.5, -0.5]
    assert rho("F a", {"a": [0.7]}) == 0.7
    assert rho("G a", {"a": [0.7]}) == 0.7


def test_until():
    # out[t] = max(b[t], min(a[t], out[t+1])), out[3] = b[3].
    #   t=3: 2.0; t=2: max(-3, min(3, 2)) = 2; t=1: max(0.5, min(-2, 2)) = 0.5; t=0: max(-1, min(1, 0.5)) = 0.5
    assert signal("a U b") == [0.5, 0.5, 2.0, 2.0]
    # ψ must eventually hold: with ψ never true, U is not satisfied however long φ holds.
    assert rho("a U false", {"a": [5.0, 5.0]}) == -RHO_MAX
    assert rho("true U b") == rho("F b")


def test_then():
    # a T b = a & X F b: F b = [2, 2, 2, 2], X F b = [2, 2, 2, -RHO_MAX].
    assert signal("a T b") == [1.0, -2.0, 2.0, -RHO_MAX]
    assert signal("a T b") == signal("a & X F b")
    # The later step must be strictly later: b now does not count.
    assert rho("a T b", {"a": [1.0, 1.0], "b": [1.0, -1.0]}) == -1.0


def test_predicate_instances_with_arguments():
    f = parse("F Reached(sausage, grill) & G !Holding(bun)")
    trace = {"Reached(sausage, grill)": [-1.0, 2.0], "Holding(bun)": [-3.0, -0.5]}
    assert robustness(f, trace) == min(2.0, 0.5)


def test_zero_is_not_satisfied_on_either_side():
    at_zero = {"a": [0.0]}
    assert rho("a", at_zero) == 0.0
    assert rho("!a", at_zero) == 0.0
    assert not satisfies(parse("a"), at_zero)
    assert not satisfies(parse("!a"), at_zero)
    assert satisfies(parse("a"), {"a": [1e-12]})
    assert satisfies(parse("!a"), {"a": [-1e-12]})


def test_shared_subformula_objects_are_evaluated_correctly():
    a = ast.Atom("a")
    sub = ast.Eventually(a)
    f = ast.And(sub, ast.Next(sub))  # one node object used twice
    assert robustness(f, TRACE) == robustness_direct(f, TRACE)


def test_signal_of_an_atom_is_a_copy():
    values = np.array(A)
    out = robustness_signal(parse("a"), {"a": values})
    out[0] = 99.0
    assert values[0] == A[0]


def _until(a: np.ndarray, b: np.ndarray) -> float:
    """ρ(a U b) at t = 0 of two predicate signals, in closed form and O(n): the max over t' of
    min(b_t', min of a over [0, t')) (METHOD.md's semantics)."""
    before = np.concatenate([[np.inf], np.minimum.accumulate(a)[:-1]])
    return float(np.max(np.minimum(b, before)))


@pytest.mark.timeout(60)  # a quadratic evaluator takes hours on 200,000 steps
def test_long_trace_is_linear_time():
    # 200,000 steps through U, F, G and X, against closed forms computed independently
    rng = np.random.default_rng(1)
    trace = {k: rng.uniform(-1, 1, 200_000) for k in "abc"}
    f = parse("(a U b) & G F c & X (b U (a | c))")
    r = robustness(f, trace)
    short = {k: v[:50] for k, v in trace.items()}
    assert robustness(f, short) == robustness_direct(f, short)
    assert _until(short["a"], short["b"]) == robustness_direct(parse("a U b"), short)  # the closed form holds
    a, b, c = trace["a"], trace["b"], trace["c"]
    # G F c is the least suffix maximum of c: its last value; X shifts by one step; & is min, | is max
    assert r == min(_until(a, b), c[-1], _until(b[1:], np.maximum(a, c)[1:]))


# -- batches -----------------------------------------------------------------------------------------

NAV = parse("(F A | F B) & F C & (!C U (A | B)) & G !D")


def _nav_batch(shape, dtype=np.float64, seed=0):
    rng = np.random.default_rng(seed)
    return {k: rng.uniform(-1, 1, shape).astype(dtype) for k in "ABCD"}


@pytest.mark.parametrize("batch", [7, 20])  # U runs per trace on floats up to 8 traces, on arrays above
@pytest.mark.parametrize("text", ["(F A | F B) & F C & (!C U (A | B)) & G !D", "A U B", "!(A U X B)"])
def test_batch_numpy_equals_per_trace(batch, text):
    formula = parse(text)
    traces_ = _nav_batch((batch, 30))
    out = batch_robustness(formula, traces_)
    assert isinstance(out, np.ndarray) and out.shape == (batch,)
    one_by_one = [{k: v[i] for k, v in traces_.items()} for i in range(batch)]
    assert out.tolist() == [robustness_direct(formula, one) for one in one_by_one]
    assert (
        batch_robustness(formula, {k: torch.from_numpy(v) for k, v in traces_.items()}).tolist()
        == out.tolist()
    )


def test_batch_any_leading_shape_and_signal():
    traces_ = _nav_batch((2, 3, 12))
    out = batch_robustness(NAV, traces_)
    sig = robustness_signal(NAV, traces_)
    assert out.shape == (2, 3) and sig.shape == (2, 3, 12)
    for i in range(2):
        for j in range(3):
            one = {k: v[i, j] for k, v in traces_.items()}
            assert out[i, j] == robustness(NAV, one)
            assert sig[i, j].tolist() == robustness_signal(NAV, one).tolist()


def test_batch_torch_equals_per_trace_and_keeps_dtype():
    traces_ = _nav_batch((5, 20))
    as_torch = {k: torch.from_numpy(v) for k, v in traces_.items()}
    out = batch_robustness(NAV, as_torch)
    assert isinstance(out, torch.Tensor) and out.dtype == torch.float64 and out.shape == (5,)
    assert out.tolist() == batch_robustness(NAV, traces_).tolist()

    as_f32 = {k: torch.from_numpy(v).float() for k, v in traces_.items()}
    out32 = batch_robustness(NAV, as_f32)
    assert out32.dtype == torch.float32 and out32.device == as_f32["A"].device
    expected = [robustness(NAV, {k: v[i] for k, v in traces_.items()}) for i in range(5)]
    np.testing.assert_allclose(out32.numpy(), expected, rtol=1e-6)


def test_torch_one_trace_with_and_without_grad():
    rng = np.random.default_rng(3)
    values = {k: rng.uniform(-1, 1, 15) for k in "ABCD"}
    expected = robustness(NAV, values)
    plain = {k: torch.tensor(v) for k, v in values.items()}
    assert robustness(NAV, plain) == expected
    graded = {k: torch.tensor(v, requires_grad=True) for k, v in values.items()}
    out = robustness_signal(NAV, graded)
    assert isinstance(out, torch.Tensor) and out[0].item() == expected
    out[0].backward()
    # The robustness is one of the inputs' values (or its negation): exactly one entry gets gradient ±1.
    grads = torch.cat([t.grad for t in graded.values()])
    assert grads.abs().sum().item() == pytest.approx(1.0)


def test_batch_mixed_inputs_and_integers():
    out = batch_robustness(parse("a & b"), {"a": np.array([[1, 2], [3, 4]]), "b": [[2.0, 0.0], [1.0, 1.0]]})
    assert out.dtype == np.float64 and out.tolist() == [1.0, 1.0]
    mixed = batch_robustness(parse("a | b"), {"a": torch.tensor([[1.0, -1.0]]), "b": [[2.0, 3.0]]})
    assert isinstance(mixed, torch.Tensor) and mixed.tolist() == [2.0]


# -- agreement with the direct evaluator -------------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(formulas(), traces())
def test_dp_equals_direct(formula, trace):
    assert robustness(formula, trace) == robustness_direct(formula, trace)


@settings(max_examples=200, deadline=None)
@given(formulas(), traces())
def test_signal_equals_direct_at_every_position(formula, trace):
    sig = robustness_signal(formula, trace)
    n = len(trace["a"])
    assert sig.shape == (n,)
    assert sig.tolist() == [robustness_direct(formula, trace, t) for t in range(n)]


@settings(max_examples=100, deadline=None)
@given(formulas(args=True, constants=False), st.integers(1, 5), st.integers(0, 2**31 - 1))
def test_dp_equals_direct_with_argument_atoms(formula, n, seed):
    rng = np.random.default_rng(seed)
    trace = {k: rng.uniform(-2, 2, n).tolist() for k in ast.predicate_keys(formula)}
    assert robustness(formula, trace) == robustness_direct(formula, trace)


@settings(max_examples=100, deadline=None)
@given(
    formulas(),
    st.integers(1, 6),
    st.sampled_from([(1,), (3,), (2, 2), (9,), (17,)]),
    st.integers(0, 2**31 - 1),
)
def test_batch_equals_per_trace(formula, n, batch, seed):
    # Batches of up to 8 traces and larger ones take different code paths for U; both must agree.
    rng = np.random.default_rng(seed)
    traces_ = {k: rng.uniform(-2, 2, (*batch, n)) for k in "abc"}
    per_trace = np.empty((*batch, n))
    for index in np.ndindex(*batch):
        one = {k: v[index] for k, v in traces_.items()}
        per_trace[index] = [robustness_direct(formula, one, t) for t in range(n)]
    assert batch_robustness(formula, traces_).tolist() == per_trace[..., 0].tolist()
    assert robustness_signal(formula, traces_).tolist() == per_trace.tolist()
    as_torch = {k: torch.from_numpy(v) for k, v in traces_.items()}
    assert batch_robustness(formula, as_torch).tolist() == per_trace[..., 0].tolist()
    assert robustness_signal(formula, as_torch).tolist() == per_trace.tolist()
    # With gradients on, U runs on tensors (the float loop would cut the graph).
    graded = {k: v.clone().requires_grad_(True) for k, v in as_torch.items()}
    assert batch_robustness(formula, graded).tolist() == per_trace[..., 0].tolist()
    assert robustness_signal(formula, graded).tolist() == per_trace.tolist()


# -- errors ------------------------------------------------------------------------------------------


def test_missing_predicate_names_it_lists_keys_and_suggests():
    f = parse("F Reached(sausage, grill) & G !obstacle")
    trace = {"Reached(sausage,grill)": [1.0], "obstacle": [1.0], "other": [0.0]}
    with pytest.raises(SpecError) as err:
        robustness(f, trace)
    text = str(err.value)
    assert "`Reached(sausage, grill)`" in err.value.message
    assert "Reached(sausage,grill)" in text and "other" in text  # the keys the trace has
    assert err.value.hint and "did you mean `Reached(sausage,grill)`" in err.value.hint
    assert err.value.span is not None and err.value.span.column == 3  # where the formula reads it


def test_missing_predicate_in_batch():
    with pytest.raises(SpecError, match="no values for `b`"):
        batch_robustness(parse("a U b"), {"a": np.zeros((2, 3))})


def test_unequal_lengths():
    with pytest.raises(SpecError, match="unequal lengths") as err:
        robustness(parse("a & b"), {"a": [1.0, 2.0], "b": [1.0]})
    assert "`a`: 2" in err.value.message and "`b`: 1" in err.value.message
    # A key the formula does not read must still have the trace's length.
    with pytest.raises(SpecError, match="unequal lengths"):
        robustness(parse("a"), {"a": [1.0, 2.0], "extra": [1.0, 2.0, 3.0]})
    with pytest.raises(SpecError, match="unequal lengths"):
        batch_robustness(parse("a & b"), {"a": np.zeros((2, 3)), "b": np.zeros((2, 4))})


def test_different_batch_shapes():
    with pytest.raises(SpecError, match="batch shapes"):
        batch_robustness(parse("a & b"), {"a": np.zeros((2, 3)), "b": np.zeros((3, 3))})


def test_empty_trace():
    with pytest.raises(SpecError, match="empty") as err:
        robustness(parse("G a"), {"a": []})
    assert "never empty" in err.value.hint
    with pytest.raises(SpecError, match="empty"):
        batch_robustness(parse("a"), {"a": np.zeros((4, 0))})
    with pytest.raises(SpecError, match="length is unknown"):
        robustness(parse("true"), {})
    with pytest.raises(SpecError, match="empty"):
        robustness_direct(parse("a"), {"a": []})


def test_non_finite_values():
    with pytest.raises(SpecError, match=r"`a` at step 1 is nan"):
        robustness(parse("F a"), {"a": [1.0, float("nan")]})
    with pytest.raises(SpecError, match=r"step 2 of trace \(1,\) is inf"):
        batch_robustness(parse("a"), {"a": np.array([[0.0, 0, 0], [0, 0, np.inf]])})
    with pytest.raises(SpecError, match="not a finite number"):
        batch_robustness(parse("a"), {"a": torch.tensor([[0.0, -torch.inf]])})
    # Huge but finite values are fine, even where their sum overflows.
    huge = torch.tensor([[1e308, 1e308]], dtype=torch.float64)
    assert batch_robustness(parse("a & b"), {"a": huge, "b": -huge}).tolist() == [-1e308]


def test_bad_values():
    with pytest.raises(SpecError, match="Booleans") as err:
        robustness(parse("a"), {"a": [True, False]})
    assert "-1" in err.value.hint
    with pytest.raises(SpecError, match="single number"):
        robustness(parse("a"), {"a": 1.0})
    with pytest.raises(SpecError, match="batch_robustness"):
        robustness(parse("a"), {"a": np.zeros((2, 3))})
    with pytest.raises(SpecError, match="map predicate keys"):
        robustness(parse("a"), [1.0, 2.0])


def test_layer_imports_no_simulator_and_no_torch():
    # torch is only used when the caller hands in tensors, so it is never imported by this layer.
    code = (
        "import sys, tltl_bench.logic.robustness, tltl_bench.logic.reference\n"
        "print(sorted(m for m in ('torch', 'mujoco', 'robosuite', 'pettingzoo') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
