"""The CBF shield: minimal corrections that keep every barrier positive, and honest fallbacks."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from tltl_bench.automata import build_fspa
from tltl_bench.envs import make
from tltl_bench.logic import parse
from tltl_bench.qp import solve_piqp
from tltl_bench.rl.product import CompiledFSPA
from tltl_bench.rl.shield import CBFShield, ShieldConfig
from tltl_bench.util.autograd import linearize_by_autograd

KEYS = ("In(A)", "In(B)", "In(C)", "In(D)")
NAV = parse("(F In(A) | F In(B)) & F In(C) & (!In(C) U (In(A) | In(B))) & G !In(D)")
CENTRES = torch.tensor([[-0.6, 0.55], [0.6, 0.55], [0.0, -0.65], [0.0, 0.05]])
RADII = torch.tensor([0.2, 0.2, 0.2, 0.3])
STEP = 0.05


def preds(p):
    return RADII - torch.linalg.vector_norm(p[:, None, :] - CENTRES[None], dim=-1)


def dyn(p, a):
    return p + STEP * a


def shield_step(shield, q, p, a):
    vt = preds(p)
    vp, jac = linearize_by_autograd(preds, dyn, p, a)
    return shield.correct(q, a, vt, vp, jac), vt, vp, jac


def test_correction_is_the_qp_optimum_and_keeps_the_barrier():
    c = CompiledFSPA(build_fspa(NAV), predicates=KEYS)
    shield = CBFShield(c, ShieldConfig(alpha=0.5))
    p = torch.tensor([[0.0, 0.40]])  # 0.05 above the obstacle's edge, heading straight down at it
    a = torch.tensor([[0.0, -1.0]])
    res, vt, _vp, _jac = shield_step(shield, c.initial(1), p, a)
    assert bool(res.intervened[0]) and not bool(res.fallback[0])
    # the barrier for D: h = −In(D); after the corrected step h(s') ≥ (1 − α) h(s)
    h_t = -vt[0, 3]
    h_next = -preds(dyn(p, res.action))[0, 3]
    assert float(h_next) >= 0.5 * float(h_t) - 1e-5
    # the same QP through piqp: min ‖ā‖² s.t. the linearised CBF rows, ā in the box
    cols = torch.tensor([2, 3])  # at q0 the barriers keep the robot out of C and D
    vp, jac = linearize_by_autograd(preds, dyn, p, a)
    G = (jac[0, cols] * 1.0).numpy()  # h = −f, so −∇h·ā ≤ h(ŝ) − (1 − α)h(s) reads ∇f·ā ≤ ...
    d = shield.config.margin  # the CBF condition is kept on h − δ
    h = ((-vp[0, cols] - d) - 0.5 * (-vt[0, cols] - d)).numpy()
    x = solve_piqp(G, h, (-1 - a[0]).numpy(), (1 - a[0]).numpy())
    assert x is not None
    assert res.correction[0].numpy() == pytest.approx(x, abs=1e-4)


@pytest.mark.parametrize("clauses", ["all", "argmax"])
def test_a_margin_by_predicate_keeps_each_barrier_above_its_own(clauses):
    c = CompiledFSPA(build_fspa(NAV), predicates=KEYS)
    lows = {}
    for margin in (0.001, {"In(D)": 0.08, "*": 0.001}):
        shield = CBFShield(c, ShieldConfig(alpha=0.5, clauses=clauses, margin=margin))
        p, q, low = torch.tensor([[0.0, 0.60]]), c.initial(1), []
        for _ in range(40):  # straight down at D, 0.25 above its edge
            res, *_ = shield_step(shield, q, p, torch.tensor([[0.0, -1.0]]))
            p = dyn(p, res.action)
            low.append(float(-preds(p)[0, 3]))  # D's barrier
        lows[isinstance(margin, dict)] = min(low)
    assert 0.001 - 1e-5 <= lows[False] < 0.002  # pressed down to the one margin
    assert 0.08 - 1e-5 <= lows[True] < 0.081  # and to D's own


def test_the_kitchens_per_state_barrier_tables_keep_a_margin_by_predicate():
    from tltl_bench.bench import safety

    margin = {"Apart": 0.02, "*": 0.005}
    core = make("cook_serve-v0", backend="path", num_envs=1, shield_options={"margin": margin})
    assert all(rt.shield._static for rt in core.runtimes.values())  # the compiled tables
    out = safety.measure("stress", backend="path", episodes=1, steps=120, shield_options={"margin": margin})
    for agent, s in out["agents"].items():  # pressed together: Apart, at its own margin
        assert 0.02 - 1e-4 <= s["cbf_min"] < 0.021 and s["traps"] == 0, (agent, s["cbf_min"])


def test_a_margin_is_given_by_predicate_key_then_name_then_star():
    cfg = ShieldConfig(margin={"Reached(red)": 0.03, "Reached": 0.02, "*": 0.01})
    assert cfg.margin_of("Reached(red)") == 0.03 and cfg.margin_of("Reached(blue)") == 0.02
    assert cfg.margin_of("Apart") == 0.01 and ShieldConfig(margin=0.004).margin_of("Apart") == 0.004
    for bad in ({"Apart": 0.02}, {"*": -1.0}, -0.1):
        with pytest.raises(ValueError, match="margin"):
            ShieldConfig(margin=bad)


def test_no_correction_when_the_action_is_already_safe():
    c = CompiledFSPA(build_fspa(NAV), predicates=KEYS)
    shield = CBFShield(c)
    p = torch.tensor([[0.9, -0.9]])
    res, *_ = shield_step(shield, c.initial(1), p, torch.tensor([[0.3, 0.2]]))
    assert not bool(res.intervened[0]) and float(res.correction_norm[0]) == 0.0
    assert float(res.cbf_min[0]) > 0


@pytest.mark.parametrize("piqp_below", [0, 100])  # the batched solver, and piqp one by one
def test_infeasible_qp_falls_back_to_holding_and_is_counted(piqp_below):
    c = CompiledFSPA(build_fspa(NAV), predicates=KEYS)
    # α = 1 and tiny bounds: from deep inside D, no allowed correction restores the barrier
    config = ShieldConfig(alpha=1.0, action_low=-0.01, action_high=0.01, piqp_below=piqp_below,
                          fallback="hold")  # fmt: skip
    shield = CBFShield(c, config)
    p = torch.tensor([[0.0, 0.05], [0.9, 0.9], [0.0, 0.3512]])
    a = torch.tensor([[0.0, 0.0], [0.0, 0.0], [0.0, -0.01]])
    res, *_ = shield_step(shield, c.initial(3), p, a)
    assert res.fallback.tolist() == [True, False, False]
    assert torch.isfinite(res.action).all()
    assert res.action[0].tolist() == [0.0, 0.0]  # hold: zero commanded velocity
    assert bool(res.intervened[2])  # the third one was feasible and corrected


@pytest.mark.parametrize("piqp_below", [0, 100])
def test_infeasible_qp_recovers_as_hard_as_the_bounds_allow(piqp_below):
    c = CompiledFSPA(build_fspa(NAV), predicates=KEYS)
    # As above, from inside D heading further in: the default fallback pushes back out at the bound.
    config = ShieldConfig(alpha=1.0, action_low=-0.01, action_high=0.01, piqp_below=piqp_below)
    shield = CBFShield(c, config)
    p = torch.tensor([[0.0, 0.10], [0.9, 0.9]])  # 5 cm above D's centre
    a = torch.tensor([[0.0, -0.01], [0.0, 0.0]])
    res, *_ = shield_step(shield, c.initial(2), p, a)
    held, *_ = shield_step(CBFShield(c, replace(config, fallback="hold")), c.initial(2), p, a)
    assert res.fallback.tolist() == [True, False] and held.fallback.tolist() == [True, False]
    assert (res.action.abs() <= 0.01 + 1e-6).all()
    # out of D (along +y, away from its centre) at the bound: the barrier h = −In(D) gains all it can
    assert res.action[0].tolist() == pytest.approx([0.0, 0.01], abs=1e-5)
    h_next = lambda r: float(-preds(dyn(p, r.action))[0, 3])  # noqa: E731
    assert h_next(res) > h_next(held) > float(-preds(dyn(p, a))[0, 3])


def test_unknown_fallback_is_refused():
    with pytest.raises(ValueError, match="fallback"):
        ShieldConfig(fallback="stop")


def test_argmax_mode_guards_only_the_most_likely_clause():
    c = CompiledFSPA(build_fspa(NAV), predicates=KEYS)
    p = torch.tensor([[0.0, 0.40]])
    _h_all, sel_all = CBFShield(c, ShieldConfig(clauses="all")).barrier_values(c.initial(1), preds(p))
    h_one, sel_one = CBFShield(c, ShieldConfig(clauses="argmax")).barrier_values(c.initial(1), preds(p))
    assert int(sel_all.sum()) == 2 and int(sel_one.sum()) == 1
    assert float(h_one[sel_one][0]) == pytest.approx(0.05, abs=1e-5)  # the obstacle, 0.05 away


def run_random(shield: bool, n: int = 64, steps: int = 200, seed: int = 0):
    core = make("nav2d-v0", num_envs=n, shield=shield)
    gen = torch.Generator().manual_seed(seed)
    core.reset(seed=seed)
    done = torch.zeros(n, dtype=torch.bool)
    live_steps, min_cbf, violations, fallbacks = 0, np.inf, 0, 0
    for _ in range(steps):
        a = torch.rand(n, 2, generator=gen) * 2 - 1
        _obs, _r, term, trunc, info = core.step({"robot": a})
        i = info["robot"]
        live = ~done
        live_steps += int(live.sum())
        cbf = i.cbf_min[live]  # barriers at the state reached: negative at a violation
        min_cbf = min(min_cbf, float(cbf.min())) if cbf.numel() else min_cbf
        violations += int((i.violated & live).sum())
        fallbacks += int((i.shield_fallback & live).sum())
        done |= term["robot"] | trunc["robot"]
    return live_steps, min_cbf, violations, fallbacks


def test_shield_keeps_every_barrier_positive_over_10000_random_steps():
    steps, min_cbf, violations, _ = run_random(shield=True)
    assert steps >= 10_000
    assert violations == 0
    assert min_cbf > 0


def test_without_the_shield_a_random_policy_violates():
    _steps, min_cbf, violations, _ = run_random(shield=False)
    assert violations > 0
    assert min_cbf < 0


def _kitchen_shields():
    core = make("cook_serve-v0", backend="path", num_envs=1, shield=True)
    return [rt.shield for rt in core.runtimes.values()]


@pytest.mark.parametrize("agent", [0, 1])
def test_per_state_barrier_tables_match_the_per_step_selection(agent):
    # Where every guarded clause has one actionable literal, the barriers are looked up per state
    # (`_static`); the general per-step selection (`_select`) must give the same barriers, values and
    # corrections in every state.
    shield = _kitchen_shields()[agent]
    assert shield._static
    general = CBFShield(shield.compiled, shield.config)
    general._static = False
    g = torch.Generator().manual_seed(0)
    n, p = 3000, len(shield.compiled.predicates)
    q = torch.randint(0, shield.compiled.num_states, (n,), generator=g)
    vt = torch.rand(n, p, generator=g) * 0.2 - 0.02
    vp = vt + (torch.rand(n, p, generator=g) - 0.5) * 0.1
    jac = torch.randn(n, p, 7, generator=g) * 0.05
    a = torch.rand(n, 7, generator=g) * 2.2 - 1.1
    for fast, slow in zip(shield.barrier_values(q, vt), general.barrier_values(q, vt)):
        assert torch.equal(fast.nan_to_num(7.0), slow.nan_to_num(7.0))
    assert torch.equal(shield.cbf_min(q, vt), general.cbf_min(q, vt))
    h, m = shield.barriers_at(q, vt)
    assert torch.equal(h.nan_to_num(7.0), general.barrier_values(q, vt)[0].nan_to_num(7.0))
    assert torch.equal(m, general.cbf_min(q, vt))
    res, ref = shield.correct(q, a, vt, vp, jac), general.correct(q, a, vt, vp, jac)
    assert torch.equal(res.intervened, ref.intervened) and torch.equal(res.fallback, ref.fallback)
    assert torch.allclose(res.action, ref.action, atol=1e-5)
    assert torch.equal(res.cbf_values.nan_to_num(7.0), ref.cbf_values.nan_to_num(7.0))
    assert res.intervened.sum() > 100 and (~res.intervened).sum() > 100


def test_rows_left_out_of_the_qp_are_those_whose_qp_optimum_is_zero():
    # The shield solves only the rows whose RL action breaks a linearised condition or the box; solving
    # every row's QP must leave the others unchanged (ā = 0) and give the same corrections.
    from tltl_bench.qp import solve_batch

    shield = _kitchen_shields()[0]
    g = torch.Generator().manual_seed(1)
    n, p = 2000, len(shield.compiled.predicates)
    q = torch.randint(0, shield.compiled.num_states, (n,), generator=g)
    vt = torch.rand(n, p, generator=g) * 0.2 - 0.02
    vp = vt + (torch.rand(n, p, generator=g) - 0.5) * 0.1
    jac = torch.randn(n, p, 7, generator=g) * 0.05
    a = torch.rand(n, 7, generator=g) * 2.2 - 1.1
    res = shield.correct(q, a, vt, vp, jac)
    cfg, dims = shield.config, torch.tensor(shield.config.dims)
    cols, sign, sel, _ = shield._barriers(q, vt)
    h_t, h_p = vt.gather(1, cols) * sign, vp.gather(1, cols) * sign
    delta = torch.tensor([cfg.margin_of(k) for k in shield.compiled.predicates])[cols]  # by predicate
    rhs = (h_p - delta) - (1 - cfg.alpha) * (h_t - delta)
    G = -(jac[..., dims].gather(1, cols[..., None].expand(-1, -1, len(dims))) * sign[..., None])
    lb, ub = -1 - a[:, dims], 1 - a[:, dims]
    every = solve_batch(G, rhs, lb, ub, mask=sel, fallback=(-a[:, dims]).clamp(lb, ub))
    skipped = ~res.intervened & ~res.fallback
    assert skipped.sum() > 100 and res.intervened.sum() > 100
    assert every.x[skipped].abs().max() < 1e-5
    solved = every.feasible & res.intervened
    assert torch.allclose(res.correction[solved][:, dims], every.x[solved], atol=1e-5)


# -- coupled barriers: one QP over both agents' actions --------------------------------------------------
APART = parse("G Apart")
GAP = 0.15  # Apart = ‖p1 − p2‖ − GAP


def _apart_calls(shields, p, a, dt=0.05):
    """Both agents' shield calls and the cross Jacobians of a two-robot single integrator (p' = p + dt·a),
    the state predicted under both actions."""
    d_now = p[0] - p[1]
    pred = p + dt * a
    d_pred = pred[0] - pred[1]
    vt = (torch.linalg.vector_norm(d_now, dim=1) - GAP)[:, None]
    vp = (torch.linalg.vector_norm(d_pred, dim=1) - GAP)[:, None]
    u = d_pred / torch.linalg.vector_norm(d_pred, dim=1, keepdim=True)
    own = [dt * u[:, None, :], -dt * u[:, None, :]]  # ∂Apart/∂a_1, ∂Apart/∂a_2: (N, 1, 2)
    calls = [(shields[i], shields[i].compiled.initial(len(vt)), a[i], vt, vp, own[i]) for i in range(2)]
    cols = torch.tensor([0])
    cross = {(0, 1): (cols, own[1]), (1, 0): (cols, own[0])}
    return calls, cross, vt


@pytest.mark.parametrize("piqp_below", [1_000, 0])  # piqp per problem, the batched solver
def test_a_coupled_barrier_is_kept_by_one_qp_over_both_actions(piqp_below):
    from tltl_bench.rl.joint import correct_jointly

    alpha = 0.5
    c = CompiledFSPA(build_fspa(APART), predicates=("Apart",))
    shields = [CBFShield(c, ShieldConfig(alpha=alpha, piqp_below=piqp_below)) for _ in range(2)]
    delta = shields[0].config.margin
    # Head on, 5 cm outside the gap, and a pair far apart that needs nothing; both push at full speed.
    p = torch.tensor([[[-0.10, 0.0], [-1.0, 0.0]], [[0.10, 0.0], [1.0, 0.0]]])
    a = torch.tensor([[[1.0, 0.0], [1.0, 0.0]], [[-1.0, 0.0], [-1.0, 0.0]]])
    calls, cross, vt = _apart_calls(shields, p, a)
    joint = correct_jointly(calls, cross)

    def apart(acts):
        return torch.linalg.vector_norm((p[0] + 0.05 * acts[0]) - (p[1] + 0.05 * acts[1]), dim=1) - GAP

    h_next = apart([r.action for r in joint])
    need = (1 - alpha) * (vt[:, 0] - delta) + delta
    assert float(h_next[0]) >= float(need[0]) - 1e-5  # the CBF condition holds at the joint next state
    assert not any(bool(r.fallback.any()) for r in joint)
    # The correction is shared: each robot brakes by the same amount (a symmetric problem), the least
    # total correction; the pair far apart is left alone.
    assert joint[0].correction[0].numpy() == pytest.approx(-joint[1].correction[0].numpy(), abs=1e-4)
    assert float(joint[0].correction_norm[1]) == 0.0 and float(joint[1].correction_norm[1]) == 0.0
    total = float(joint[0].correction_norm[0] ** 2 + joint[1].correction_norm[0] ** 2)
    # the stacked QP by piqp: min ‖ā1‖² + ‖ā2‖² s.t. −∇h·[ā1; ā2] ≤ h(ŝ) − δ − (1 − α)(h(s) − δ)
    g = torch.cat([calls[0][5][0, 0], calls[1][5][0, 0]])
    rhs = float((calls[0][4][0, 0] - delta) - (1 - alpha) * (vt[0, 0] - delta))
    lo, hi = torch.cat([-1 - a[0, 0], -1 - a[1, 0]]), torch.cat([1 - a[0, 0], 1 - a[1, 0]])
    x = solve_piqp((-g)[None].double(), torch.tensor([rhs]).double(), lo.double(), hi.double())
    assert total == pytest.approx(float((np.asarray(x) ** 2).sum()), rel=1e-3)
    # Each shield alone, the other robot held still, lets each close half the gap: together they break
    # the condition.
    alone = [
        shields[i].correct(calls[i][1], a[i], vt, (torch.linalg.vector_norm(
            (p[i] + 0.05 * a[i]) - p[1 - i], dim=1) - GAP)[:, None], calls[i][5])
        for i in range(2)
    ]  # fmt: skip
    assert float(apart([r.action for r in alone])[0]) < float(need[0]) - 1e-3


def _alone(p, a, i, dt=0.05):
    """Agent i's `alone` entry of `correct_jointly` in `_apart_calls`' world: Apart and its Jacobian by
    agent i's action at the state predicted with the other robot held still."""
    d = (p[i] + dt * a[i]) - p[1 - i]
    norm = torch.linalg.vector_norm(d, dim=1, keepdim=True)
    return (norm - GAP), dt * (d / norm)[:, None, :], torch.tensor([0])


@pytest.mark.parametrize("piqp_below", [1_000, 0])
def test_each_share_of_a_coupled_barrier_is_kept_alone(piqp_below):
    """One robot makes way at full speed while the other comes on at full speed: the stacked condition
    holds as commanded (the gap stays), but a robot stopped where it stands (a contact, a joint limit)
    would leave the other's approach unguarded. With each share alone, the robot that comes on brakes
    so that the condition holds with the other held still; the one making way is left alone."""
    from tltl_bench.rl.joint import correct_jointly

    alpha = 0.5
    c = CompiledFSPA(build_fspa(APART), predicates=("Apart",))
    shields = [CBFShield(c, ShieldConfig(alpha=alpha, piqp_below=piqp_below)) for _ in range(2)]
    delta = shields[0].config.margin
    p = torch.tensor([[[-0.10, 0.0]], [[0.10, 0.0]]])  # 5 cm outside the gap
    a = torch.tensor([[[-1.0, 0.0]], [[-1.0, 0.0]]])  # robot 0 makes way, robot 1 comes on
    calls, cross, vt = _apart_calls(shields, p, a)
    need = float((1 - alpha) * (vt[0, 0] - delta) + delta)
    stacked = correct_jointly(calls, cross)
    assert float(stacked[0].correction_norm[0]) == 0.0 and float(stacked[1].correction_norm[0]) == 0.0
    held = lambda r: float(torch.linalg.vector_norm(p[1] + 0.05 * r.action - p[0], dim=1)[0]) - GAP  # noqa: E731
    assert held(stacked[1]) < need - 0.01  # robot 0 stopped: robot 1 breaks the condition
    calls = [(*call, None, _alone(p, a, i)) for i, call in enumerate(calls)]
    shared = correct_jointly(calls, cross)
    assert float(shared[0].correction_norm[0]) < 1e-5
    # robot 0 stopped: the condition holds, on the margin's kept part (`ShieldConfig.alone_margin`)
    kept = shields[0].config.alone_margin * delta
    alone = float((1 - alpha) * (vt[0, 0] - kept) + kept)
    assert 0 < kept < delta and held(shared[1]) >= alone - 1e-4
    assert held(shared[1]) == pytest.approx(alone, abs=1e-3)  # and robot 1 brakes no more than that
    both = torch.linalg.vector_norm(
        (p[0] + 0.05 * shared[0].action) - (p[1] + 0.05 * shared[1].action), dim=1
    )
    assert float(both[0]) - GAP >= need - 1e-4  # as commanded, too


def test_coupling_is_validated():
    with pytest.raises(ValueError, match="coupling"):
        ShieldConfig(coupling="both")
    with pytest.raises(ValueError, match="alone_margin"):
        ShieldConfig(alone_margin=1.5)
