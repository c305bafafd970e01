"""The FSPA-augmented MDP: batched transitions, the Eq. 11 reward and its explanations."""

from __future__ import annotations

import numba
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from tltl_bench.automata import build_fspa
from tltl_bench.logic import parse
from tltl_bench.rl.product import CompiledFSPA

from strategies import formulas

NAV = parse("(F In(A) | F In(B)) & F In(C) & (!In(C) U (In(A) | In(B))) & G !In(D)")
KEYS = ("In(A)", "In(B)", "In(C)", "In(D)")


def values(*rows):
    return torch.tensor(rows, dtype=torch.float32)


@settings(max_examples=60, deadline=None)
@given(formulas(max_leaves=7), st.integers(0, 2**31 - 1))
def test_batched_transitions_agree_with_the_automaton(formula, seed):
    fspa = build_fspa(formula)
    keys = ("a", "b", "c")
    c = CompiledFSPA(fspa, predicates=keys)
    rng = np.random.default_rng(seed)
    n, steps = 16, 5
    vals = rng.uniform(-1, 1, size=(steps, n, 3))
    vals = np.where(np.abs(vals) < 1e-3, 0.5, vals)
    q = c.initial(n)
    ref = [fspa.initial] * n
    for t in range(steps):
        q, _ = c.step(q, torch.tensor(vals[t], dtype=torch.float32))
        ref = [fspa.step(ref[i], {k: vals[t, i, j] > 0 for j, k in enumerate(keys)}) for i in range(n)]
        assert q.tolist() == ref


def test_transitions_of_the_nav2d_automaton():
    fspa = build_fspa(NAV)
    c = CompiledFSPA(fspa, predicates=KEYS)
    q = c.initial(3)
    # env 0 enters A, env 1 enters D (trap), env 2 stays outside everything
    q, _ = c.step(q, values([0.1, -1, -1, -1], [-1, -1, -1, 0.2], [-1, -1, -1, -1]))
    assert bool(c.is_trap[q[1]]) and not bool(c.is_trap[q[0]])
    assert q[2] == fspa.initial and q[0] != fspa.initial
    q, _ = c.step(q, values([-1, -1, 0.3, -1], [-1, -1, -1, -1], [-1, -1, -1, -1]))
    assert bool(c.accepting[q[0]])


def test_reward_is_the_best_clause_of_the_progress_guard():
    c = CompiledFSPA(build_fspa(NAV), predicates=KEYS)
    q = c.initial(2)
    # At q0 the progress clauses include `In(A) & !In(C) & !In(D)`: its min at these values is In(A).
    v = values([-0.4, -0.9, -0.8, -0.7], [-0.9, -0.2, -0.5, -0.6])
    info = c.advance(q, v, torch.zeros(2, 2))[0]
    assert not info.waiting.any()
    # The best clause's least satisfied literal: env 0 → In(A) = −0.4, env 1 → In(B) = −0.2 (a clause to
    # the accepting state through In(C) would score min(In(A), In(C)) or similar, never higher).
    assert info.reward.tolist() == pytest.approx([-0.4, -0.2])
    text = c.explain(0, info, 0, v)
    assert "In(A)" in text and "q0 →" in text and "-0.4" in text


def test_waiting_state_reward_is_minus_the_effort():
    # `Ready` is the environment's; the agent can only wait for it, then `Go`.
    fspa = build_fspa(parse("F (Ready T Go)"))
    c = CompiledFSPA(fspa, actionable={"Go"}, predicates=("Go", "Ready"))
    assert c.waits[fspa.initial]
    action = torch.tensor([[3.0, 4.0]])
    info = c.advance(c.initial(1), values([0.5, -1.0]), action)[0]
    assert bool(info.waiting[0]) and float(info.reward[0]) == pytest.approx(-5.0)
    assert "waits on the environment" in c.explain(fspa.initial, info, 0)
    # Once Ready has been seen, the agent acts: reward = ρ(Go).
    q, _ = c.step(c.initial(1), values([-1.0, 0.5]))
    info = c.advance(q, values([-0.25, -1.0]), action)[0]
    assert not bool(info.waiting[0]) and float(info.reward[0]) == pytest.approx(-0.25)


def test_non_actionable_literals_gate_their_clause_and_are_filtered_out_of_its_min():
    fspa = build_fspa(parse("F (!Go & Customer)"))
    c = CompiledFSPA(fspa, actionable={"Go"}, predicates=("Customer", "Go"))
    q = c.initial(2)
    action = torch.tensor([[0.3], [0.3]])
    # env 0: the customer is here, so the clause is open and its reward is ρ(!Go), not min(ρ(!Go), 2.0);
    # env 1: no customer, the clause is closed, and with !Go already true the agent waits: −‖a‖.
    info = c.advance(q, values([2.0, -0.7], [-3.0, -0.7]), action)[0]
    assert info.reward.tolist() == pytest.approx([0.7, -0.3])
    assert info.waiting.tolist() == [False, True]


def test_a_closed_clause_rewards_its_actionable_literal_not_the_environments():
    # `Timer` runs only while `Go` holds (the ketchup time over the bun): until it has passed, the
    # reward is ρ(Go), however far the timer is, below 0 and above it alike (keep Go true).
    fspa = build_fspa(parse("F (Go & Timer)"))
    c = CompiledFSPA(fspa, actionable={"Go"}, predicates=("Go", "Timer"))
    info = c.advance(c.initial(2), values([-0.2, -0.9], [0.3, -0.9]), torch.tensor([[0.4], [0.4]]))[0]
    assert info.reward.tolist() == pytest.approx([-0.2, 0.3])
    assert not info.waiting.any()
    assert "Go" in c.explain(fspa.initial, info, 0)


def test_a_clause_that_only_asks_to_stay_away_waits_with_minus_the_effort():
    # Not `Near` until `Ready` (Baxter keeps off the plate until the hot dog is ready): away, it waits.
    fspa = build_fspa(parse("(!Near U Ready) & F Near"))
    c = CompiledFSPA(fspa, actionable={"Near"}, predicates=("Near", "Ready"))
    info = c.advance(c.initial(1), values([-0.5, -1.0]), torch.tensor([[0.3, 0.4]]))[0]
    assert bool(info.waiting[0]) and float(info.reward[0]) == pytest.approx(-0.5)


def test_predicate_columns_may_include_unused_ones_but_not_miss_used_ones():
    fspa = build_fspa(parse("F a"))
    c = CompiledFSPA(fspa, predicates=("z", "a"))
    q, _ = c.step(c.initial(1), values([5.0, 0.5]))
    assert bool(c.accepting[q[0]])
    with pytest.raises(ValueError, match="missing"):
        CompiledFSPA(fspa, predicates=("z",))


def _reference_step_and_reward(c: CompiledFSPA, q, values_next, action):
    """`step` and `reward` as (N, K, L) masks over `literal_values`: the plain reading of the docstring."""
    clauses = c.out_clause[q]
    raw = c.literal_values(values_next, clauses)
    cr = torch.where(c.out_valid[q], raw.amin(dim=-1), torch.full(clauses.shape, -torch.inf))
    edge = c.clause_edge[clauses.gather(1, cr.argmax(dim=1, keepdim=True)).squeeze(1)]
    act = c.lit_actionable[clauses]
    clause_val, clause_lit = torch.where(act, raw, torch.inf).min(dim=-1)
    env_ok = torch.where(act | (c.lit_sign[clauses] == 0), torch.ones_like(raw), raw) > 0
    mask = c.progress_mask[q].gather(1, clauses) & c.out_valid[q] & env_ok.all(dim=-1)
    best, k = torch.where(mask, clause_val, -torch.inf).max(dim=1)
    waiting = ~mask.any(dim=1)
    literal = torch.where(waiting, -1, clause_lit.gather(1, k[:, None]).squeeze(1))
    clause = torch.where(waiting, -1, clauses.gather(1, k[:, None]).squeeze(1))
    # No open clause: the clause of D(q) whose least task literal is largest, if that literal is unmet
    # or the clause has a positive task literal (one to keep true while the environment's comes).
    task = c.task_column[c.lit_index[clauses]] & (c.lit_sign[clauses] != 0)
    t_raw = torch.where(task, raw, torch.inf)
    t_val, t_lit = t_raw.min(dim=-1)
    has = task.any(dim=-1) & c.progress_mask[q].gather(1, clauses) & c.out_valid[q]
    t_best, tk = torch.where(has, t_val, -torch.inf).max(dim=1)
    positive = ((c.lit_sign[clauses] > 0) & task).any(dim=-1).gather(1, tk[:, None]).squeeze(1)
    use = waiting & (t_best > -torch.inf) & ((t_best <= 0) | positive)
    best = torch.where(use, t_best, best)
    clause = torch.where(use, clauses.gather(1, tk[:, None]).squeeze(1), clause)
    literal = torch.where(use, t_lit.gather(1, tk[:, None]).squeeze(1), literal)
    waiting = waiting & ~use
    reward = torch.where(waiting, -torch.linalg.vector_norm(action, dim=-1), best)
    return c.edge_dst[edge], edge, reward, waiting, clause, literal, use


def _kitchen_automata():
    from tltl_bench.envs import make

    core = make("cook_serve-v0", backend="path", num_envs=1)
    return [rt.compiled for rt in core.runtimes.values()]


@pytest.mark.parametrize("which", ["nav", "jaco", "baxter"])
def test_per_state_tables_give_the_masked_clause_computation(which):
    # `step` and `advance` read per-state tables of the real literals only; they must agree
    # exactly with the (N, K, L) masks over every padded literal, ties included (values drawn from a
    # few levels, so that clauses and literals tie often), in every state.
    c = (
        CompiledFSPA(build_fspa(NAV), predicates=KEYS)
        if which == "nav"
        else _kitchen_automata()[which == "baxter"]
    )
    g = torch.Generator().manual_seed(0)
    n, p = 4000, len(c.predicates)
    q = torch.randint(0, c.num_states, (n,), generator=g)
    levels = torch.tensor([-2.0, -0.5, -0.01, 0.0, 0.01, 0.5, 2.0])
    vals = levels[torch.randint(0, len(levels), (n, p), generator=g)]
    smooth = torch.rand(n, 1, generator=g) < 0.5
    vals = torch.where(smooth, torch.rand(n, p, generator=g) * 4 - 2, vals)
    action = torch.rand(n, 3, generator=g)
    q_ref, edge_ref, reward_ref, waiting_ref, clause_ref, literal_ref, fallback = _reference_step_and_reward(
        c, q, vals, action
    )
    q_next, edge = c.step(q, vals)
    info, q_next2, edge2 = c.advance(q, vals, action)
    for got_q, got_edge, got in ((q_next, edge, info), (q_next2, edge2, info)):
        assert torch.equal(got_q, q_ref) and torch.equal(got_edge, edge_ref)
        assert torch.equal(got.reward, reward_ref) and torch.equal(got.waiting, waiting_ref)
        assert torch.equal(got.clause, clause_ref) and torch.equal(got.literal, literal_ref)
    assert len(set(q.tolist())) == c.num_states and (~waiting_ref).any() and waiting_ref.any()
    # The kitchen's waits have closed clauses with a task literal to make true (Jaco: the bottle over the
    # bun while the ketchup time runs; Baxter: off the plate until a hot dog is served); nav2d has none.
    assert bool(fallback.any()) == (which != "nav")


def test_threads_split_the_batch_without_changing_it():
    # Large batches are split into one chunk per thread (as many as torch uses); the chunks must
    # cover every environment exactly as one thread does.
    if numba.get_num_threads() < 2:
        pytest.skip("numba has one thread here: nothing is split")
    c = _kitchen_automata()[0]
    g = torch.Generator().manual_seed(3)
    n = 3001
    q = torch.randint(0, c.num_states, (n,), generator=g)
    vals = torch.rand(n, len(c.predicates), generator=g) * 4 - 2
    action = torch.rand(n, 3, generator=g)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = c.advance(q, vals, action)
        torch.set_num_threads(2)
        two = c.advance(q, vals, action)
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(one[1], two[1]) and torch.equal(one[2], two[2])
    for field in ("reward", "waiting", "clause", "literal"):
        assert torch.equal(getattr(one[0], field), getattr(two[0], field))
