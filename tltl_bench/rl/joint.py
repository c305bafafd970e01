"""One step's shield corrections solved together: each agent's own QPs in one solver call, the coupled
barriers' joint QPs over the agents' stacked actions, and the recovering fallback of infeasible ones.

`CBFShield` (`tltl_bench.rl.shield`) poses each agent's conditions; `correct_jointly` decides which rows
need which QP and solves them (`tltl_bench.qp`: the batched solver, or piqp for a few rows).

On the tensor route (`tltl_bench.util.compiled.route`: a GPU) the rows are not gathered: every row's QP
is posed and solved, and masks keep the answers of the rows that need them (a gather of the rows that
need a QP has a size that only the device knows, so the host would wait for it). A row that needs no
correction has ā = 0 as its QP's answer (the RL action keeps every condition and its bounds), so
both routes give the same corrections, to the solver's tolerance.
"""

from __future__ import annotations

import torch

from tltl_bench.qp import solve_batch, solve_piqp
from tltl_bench.util import compiled, lazy


def _solve(problems, below: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Solve shield QPs ``(G, h, lb, ub, sel, hold)`` (each over its own rows, G (B_i, K_i, D)) with one
    solver call: piqp on each problem when fewer than `below` in all, else the batched solver with the
    rows of G padded to the widest (masked out). Returns x (ΣB, D) and feasibility (ΣB,)."""
    if sum(p[0].shape[0] for p in problems) < below:
        xs, oks = zip(*(_solve_each(*p) for p in problems))
        return torch.cat(xs), torch.cat(oks)
    width = max(p[0].shape[1] for p in problems)

    def pad(t: torch.Tensor, fill) -> torch.Tensor:
        extra = width - t.shape[1]
        if extra == 0:
            return t
        shape = (t.shape[0], extra, *t.shape[2:])
        return torch.cat([t, torch.full(shape, fill, dtype=t.dtype, device=t.device)], dim=1)

    cat = lambda ts: ts[0] if len(ts) == 1 else torch.cat(ts)  # noqa: E731
    res = solve_batch(
        cat([pad(p[0], 0.0) for p in problems]),
        cat([pad(p[1], 0.0) for p in problems]),
        cat([p[2] for p in problems]),
        cat([p[3] for p in problems]),
        mask=cat([pad(p[4], False) for p in problems]),
        fallback=cat([p[5] for p in problems]),
    )
    return res.x, res.feasible


def _recovered(
    problem, x: torch.Tensor, ok: torch.Tensor, fallback: str, dense: bool = False
) -> torch.Tensor:
    """x with the infeasible problems' answers replaced by the recovering fallback's (`recover`; with
    `dense`, computed for every problem and kept where infeasible)."""
    if dense:
        return torch.where(ok[:, None], x, recover(*problem).to(x.dtype)) if fallback == "recover" else x
    bad = torch.nonzero(~ok).flatten()
    if len(bad) and fallback == "recover":
        x = x.clone()
        x[bad] = recover(*(t.index_select(0, bad) for t in problem))
    return x


def correct_jointly(calls, cross=None) -> list:
    """Several shields' corrections of one step (one per agent), with as few QP solves as they need:
    each shield's `ShieldResult`, in the order of `calls`.

    `calls` holds ``(shield, q, action, values_t, values_pred, jac_pred[, ahead[, alone]])`` tuples, the
    arguments of `CBFShield.correct` (and `alone`, below). Without `cross`, each agent's QPs are its own and the results are the same as
    separate calls give (to the solver's tolerance), but the batched solver's fixed cost is paid once.
    When fewer rows than the smallest ``piqp_below`` of the shields need a correction, each goes to
    piqp directly.

    **Coupled barriers.** `cross` maps ``(i, j)`` (positions in `calls`) to ``(columns, jacobian)``: the
    predicate columns of agent i whose values depend on agent j's action, and their (N, P_i, A_j)
    Jacobian with respect to it (only those columns are read; a lazy one with ``rows(ix, cols)`` is
    computed for the rows that need it). The values `values_pred` must then be predicted under every
    agent's action. A barrier on such a column couples the agents: its condition reads
    ``h(ŝ) + ∇_{a_i} h ā_i + ∇_{a_j} h ā_j ≥ (1 − α) h(s_t)``. In an environment where a coupled
    condition is broken by the RL actions, or by the corrections each agent's own QP found, the agents
    it couples get one QP over their stacked actions: min Σ_i ‖ā_i‖², every barrier of each agent, each
    coupled one with its terms in every agent's correction, each agent's bounds. Everything else stays
    per agent. Infeasible joint QPs get the same fallback, on the stacked problem. With look-ahead
    conditions, a `cross` entry holds their Jacobian third (``(columns, jacobian, jacobian_ahead)``).

    **Each share alone.** The stacked condition trusts every agent to move as commanded: one robot
    may make room for the other's approach. Where it moves less (its hand stopped by a contact, its
    arm slowed at a joint limit), the other's approach is left unguarded. With ``alone = (values,
    jacobian, columns)`` in an agent's call, its predicates and their Jacobian by its own action at the
    state predicted with the other agents held still, and the coupled predicate columns, each coupled
    barrier also gets the condition ``h(ŝ_i) + ∇_{a_i} h ā_i ≥ (1 − α) h(s_t)`` (the per-agent rule,
    no terms in the other agents' corrections). Together with the stacked one, the condition then
    holds to first order whether each agent moves as commanded or stays where it is, so each agent's
    share is safe on its own; one agent may still take a larger share of the correction than the
    other where the other's own motion allows it.

    **Look-ahead.** With ``ahead = (values, jacobian)``, the predicate values at the state two steps on
    (this step's action, then zero action: ŝ₂) and their Jacobian by this step's action, each barrier
    also gets the condition ``h(ŝ₂) − δ ≥ (1 − α)(h(ŝ₁) − δ)``: after this step, doing nothing on the
    next one would still keep the barrier's CBF condition. For an arm whose velocity carries into the
    next step (the kitchen's ``p' = p + damping·dt·v + gain·a``), the one-step condition alone lets
    the shield command a hard move that keeps this step's barrier but leaves a velocity the next step
    cannot brake (its QP is infeasible); with the look-ahead, holding still next step stays a feasible
    answer wherever the model is right.
    """
    posed = [sh._pose(*args) for sh, *args in calls]
    n = posed[0].action.shape[0] if posed else 0
    dev = posed[0].action.device if posed else torch.device("cpu")
    dense = bool(posed) and compiled.tensor_route(posed[0].action)
    every = torch.arange(n, device=dev)
    cross = {k: v for k, v in (cross or {}).items() if len(v[0])}
    group = sorted({i for key in cross for i in key})
    below = 0 if dense else min((p.shield.config.piqp_below for p in posed), default=0)
    joint = torch.zeros(n, dtype=torch.bool, device=dev)
    coupled: dict[int, torch.Tensor] = {}  # per agent of the group: (N, K) its barrier slots that are coupled
    if group:
        for i in group:
            p = posed[i]
            cols, _sign, real = p.shield._barrier_slots(p)
            mine = [v[0] for (a, _b), v in cross.items() if a == i]
            mask = torch.zeros(real.shape, dtype=torch.bool, device=dev)
            if mine:
                mask = torch.isin(cols, torch.cat(mine).to(dev)) & real
            coupled[i] = mask
            # A coupled condition the RL actions break: the agents share its correction.
            joint |= (mask & (p.all_rhs() < 0)).any(dim=1)
    corr: list[torch.Tensor | None] = [None] * len(posed)
    fell: list[torch.Tensor | None] = [None] * len(posed)
    want = [p.need & ~joint if group and k in group else p.need for k, p in enumerate(posed)]
    own = [every if dense else torch.nonzero(w).flatten() for w in want]  # the rows posed
    todo = [k for k, ix in enumerate(own) if len(ix)]
    if todo:
        problems = [posed[k].shield._rows(posed[k], own[k]) for k in todo]
        by_width: dict[int, list[int]] = {}
        for t in range(len(todo)):
            by_width.setdefault(problems[t][0].shape[2], []).append(t)
        total = sum(len(own[k]) for k in todo)
        for ts in by_width.values():
            x, ok = _solve([problems[t] for t in ts], below if total < below else 0)
            start = 0
            for t in ts:
                k, stop = todo[t], start + len(own[todo[t]])
                p = posed[k]
                xk = _recovered(problems[t], x[start:stop], ok[start:stop], p.shield.config.fallback, dense)
                failed = ~ok[start:stop]
                if dense:  # only the rows that need a correction take it
                    xk, failed = torch.where(want[k][:, None], xk, 0.0), failed & want[k]
                corr[k] = torch.zeros(n, len(p.dims), dtype=p.action.dtype, device=dev)
                corr[k][own[k]] = xk.to(p.action.dtype)
                fell[k] = torch.zeros(n, dtype=torch.bool, device=dev)
                fell[k][own[k]] = failed
                start = stop
    if group:
        joint |= _broken_by_corrections(posed, group, cross, coupled, corr, joint, dense)
        if dense:
            _solve_joint(posed, group, cross, every, corr, fell, below, where=joint)
        else:
            rows = torch.nonzero(joint).flatten()
            if len(rows):
                _solve_joint(posed, group, cross, rows, corr, fell, below)
    return [p.shield._finish(p, corr[k], fell[k]) for k, p in enumerate(posed)]


def _cross_block(p, rows: torch.Tensor, entry, dims: torch.Tensor) -> torch.Tensor:
    """(B, K, D_j) the terms of agent i's barrier conditions (G ā ≤ h, posed by `p`) in agent j's
    correction at rows `rows`: −sign·∂f/∂a_j of each barrier's predicate f on j's shielded dimensions
    `dims`, where f is among the coupled columns (0 elsewhere). `entry` is `cross`'s ``(columns,
    jacobian)``, with the look-ahead's Jacobian third where `p` has look-ahead conditions."""
    cols, jac = entry[0], entry[1]
    parts = [(p.shield._slots_of(p, rows), jac)]
    if p.ahead is not None:
        ahead = entry[2] if len(entry) > 2 else None
        keep = 1.0 - p.shield.config.alpha
        parts.append(
            (
                p.shield._slots_of(p.ahead, rows),
                None if ahead is None else lazy.RowsDifference(ahead, jac, keep),
            )
        )
    if p.alone is not None:  # the other agents held still: no terms in their corrections
        parts.append((p.shield._slots_of(p.alone, rows), None))
    blocks = []
    for (slot_col, sign, real), j in parts:
        d = len(dims)
        if j is None:
            blocks.append(torch.zeros(*slot_col.shape, d, dtype=sign.dtype, device=sign.device))
            continue
        # Every barrier's column and every coupled column is one of the agent's predicate columns.
        place = torch.full((len(p.shield.compiled.predicates),), -1, dtype=torch.long, device=sign.device)
        place[cols] = torch.arange(len(cols))
        where = place[slot_col]  # (B, K): the barrier's place among `cols`, −1 if not coupled
        got = lazy.rows(j, rows, cols).index_select(2, dims).to(sign.dtype)  # (B, C, D_j)
        g = got.gather(1, where.clamp(min=0)[..., None].expand(-1, -1, d))
        blocks.append(
            torch.where(((where >= 0) & real)[..., None], -sign[..., None] * g, torch.zeros_like(g))
        )
    return blocks[0] if len(blocks) == 1 else torch.cat(blocks, dim=1)


def _broken_by_corrections(
    posed, group, cross, coupled, corr, joint, dense: bool = False, tol: float = 1e-6
) -> torch.Tensor:
    """(N,) the rows (not yet `joint`) where the corrections the agents' own QPs found, added together,
    break one of their coupled conditions (with `dense`, tested in every row and masked)."""
    n = len(joint)
    out = torch.zeros(n, dtype=torch.bool, device=joint.device)
    for i in group:
        p = posed[i]
        partners = [(j, entry) for (a, j), entry in cross.items() if a == i and corr[j] is not None]
        if not partners:
            continue
        moved = torch.zeros(n, dtype=torch.bool, device=joint.device)
        for j, _entry in partners:
            moved |= corr[j].abs().amax(dim=1) > 0
        candidate = moved & ~joint & coupled[i].any(dim=1)
        rows = torch.arange(n, device=joint.device) if dense else torch.nonzero(candidate).flatten()
        if not len(rows):
            continue
        G, h, _lb, _ub, sel, _hold = p.shield._rows(p, rows)
        lhs = torch.zeros_like(h)
        if corr[i] is not None:
            lhs = lhs + (G @ corr[i][rows].to(G.dtype)[..., None])[..., 0]
        for j, entry in partners:
            g = _cross_block(p, rows, entry, posed[j].dims).to(G.dtype)
            lhs = lhs + (g @ corr[j][rows].to(G.dtype)[..., None])[..., 0]
        bad = (sel & (lhs > h + tol)).any(dim=1)
        if dense:
            out |= candidate & bad
        else:
            out[rows[bad]] = True
    return out


def _solve_joint(posed, group, cross, rows, corr, fell, below, where: torch.Tensor | None = None) -> None:
    """The joint QPs of `rows` over the stacked corrections of the agents of `group` (see
    `correct_jointly`); writes each agent's share into `corr` and `fell` (in place); with `where`
    ((B,) bool), only in those of the rows (the tensor route poses every row)."""
    parts = [posed[i].shield._rows(posed[i], rows) for i in group]
    dims = [len(posed[i].dims) for i in group]
    widths = [part[0].shape[1] for part in parts]
    dtype = parts[0][0].dtype
    B, K, D = len(rows), sum(widths), sum(dims)
    G = torch.zeros(B, K, D, dtype=dtype, device=rows.device)
    r0 = 0
    for a, i in enumerate(group):
        c0 = 0
        for b, j in enumerate(group):
            if a == b:
                block = parts[a][0]
            elif (i, j) in cross:
                block = _cross_block(posed[i], rows, cross[(i, j)], posed[j].dims)
            else:
                block = None
            if block is not None:
                G[:, r0 : r0 + widths[a], c0 : c0 + dims[b]] = block.to(dtype)
            c0 += dims[b]
        r0 += widths[a]
    problem = (G, *(torch.cat([part[k].to(dtype) if k != 4 else part[k] for part in parts], dim=1)
                    for k in range(1, 6)))  # fmt: skip
    x, ok = _solve([problem], below)
    fallback = "recover" if any(posed[i].shield.config.fallback == "recover" for i in group) else "hold"
    x = _recovered(problem, x, ok, fallback, dense=where is not None)
    c0 = 0
    for a, i in enumerate(group):
        p = posed[i]
        if corr[i] is None:
            corr[i] = torch.zeros(len(p.need), dims[a], dtype=p.action.dtype, device=rows.device)
            fell[i] = torch.zeros(len(p.need), dtype=torch.bool, device=rows.device)
        share, failed = x[:, c0 : c0 + dims[a]].to(p.action.dtype), ~ok
        if where is not None:
            share = torch.where(where[:, None], share, corr[i][rows])
            failed = torch.where(where, failed, fell[i][rows])
        corr[i][rows] = share
        fell[i][rows] = failed
        c0 += dims[a]


RECOVER_WEIGHT = 1e4
"""The weight w of the conditions' violation against the correction's size in the recovering fallback
(both in action units): large, so that the fallback breaks the conditions as little as it can."""


def recover(G, h, lb, ub, mask, hold, weight: float = RECOVER_WEIGHT) -> torch.Tensor:
    """The recovering fallback of infeasible shield QPs (``G ā ≤ h`` on the rows of `mask`, lb ≤ ā ≤ ub;
    (B, K, D), (B, K), (B, D), (B, D), (B, K)): per problem the ā of ``min ½‖ā‖² + ½w‖σ‖²`` subject to
    ``ĝ ā − σ ≤ ĥ``, σ ≥ 0 and the bounds, with each row scaled to unit length (rows with no gradient
    cannot be helped and are left out). Always feasible; `hold` where the solver still fails."""
    B, K, D = G.shape
    norm = torch.linalg.vector_norm(G, dim=2)
    real = mask & (norm > 1e-12)
    scale = torch.where(real, norm, torch.ones_like(norm))
    Gn = G / scale[..., None]
    hn = torch.where(real, h / scale, torch.zeros_like(h))
    eye = torch.eye(K, dtype=G.dtype, device=G.device).expand(B, K, K)
    zeros = torch.zeros(B, K, dtype=G.dtype, device=G.device)
    P = _recover_weights(D, K, float(weight), G.dtype, G.device)
    res = solve_batch(
        torch.cat([Gn, -eye], dim=2),
        hn,
        torch.cat([lb, zeros], dim=1),
        torch.cat([ub, torch.full_like(zeros, torch.inf)], dim=1),
        mask=real,
        P_diag=P,
        fallback=torch.cat([hold, zeros], dim=1),
    )
    x = res.x[:, :D].to(hold.dtype)
    return torch.where(res.feasible[:, None], x, hold)


_WEIGHTS: dict[tuple, torch.Tensor] = {}


def _recover_weights(D: int, K: int, weight: float, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """(D + K,) the recovering QP's diagonal: 1 for the correction, `weight` for the slacks; one tensor
    per shape, dtype and device, so that the solver checks it once on the tensor route."""
    key = (D, K, weight, dtype, device)
    P = _WEIGHTS.get(key)
    if P is None:
        P = _WEIGHTS.setdefault(key, torch.cat([torch.ones(D, dtype=dtype, device=device),
                                                torch.full((K,), weight, dtype=dtype, device=device)]))  # fmt: skip
    return P


def _solve_each(G, h, lb, ub, mask, hold, tol: float = 1e-6):
    """piqp on each problem in turn; infeasible (or inaccurate) answers fall back to `hold`."""
    xs, oks = [], []
    for i in range(G.shape[0]):
        rows = mask[i]
        Gi, hi = G[i][rows].double(), h[i][rows].double()
        x = solve_piqp(Gi, hi, lb[i].double(), ub[i].double())
        ok = x is not None
        if ok:
            xt = torch.from_numpy(x.copy())
            viol = max(float((Gi @ xt - hi).max()) if rows.any() else 0.0,
                       float((lb[i] - xt).max()), float((xt - ub[i]).max()))  # fmt: skip
            ok = viol <= tol
        xs.append(torch.from_numpy(x.copy()).to(hold.dtype) if ok else hold[i])
        oks.append(ok)
    return torch.stack(xs), torch.tensor(oks, dtype=torch.bool)


__all__ = ["RECOVER_WEIGHT", "correct_jointly", "recover"]
