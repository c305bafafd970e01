"""The kitchen's predicate library: small torch functions of a batch of `KitchenState`s.

Each predicate instance (``Reached(sausage)``, ``SafeBox(zmin)``, ``GripperOpen``) is a bounded
robustness value per environment, evaluated for one agent (its own end effector, gripper and home), and
is true when > 0. A predicate is **actionable** when the agent can raise its value by acting (reaching,
grasping, carrying, flipping the switch) and non-actionable when only the environment moves it (time,
the customer, the hot-dog detector); see METHOD.md, "Reward". The library imports only torch, so any
backend of this world (the robosuite one of `cook_serve-v0`, a batched path backend) can use it.

Values and bounds (every value is clamped to [−BOUND, BOUND] = [−2, 2]):

================================  =========================================================  ==========
predicate                         value (p = the agent's end effector, g its gripper)          actionable
================================  =========================================================  ==========
Reached(t), t ∈ sausage, ketchup, r − ‖p − point(t)‖, r = 3 cm (5 cm for home); point: the       yes
switch, red, home                 sausage's centre, the bottle's neck, the switch knob, the
                                  red plate's rim on Baxter's side, the agent's home
GripperOpen / GripperClosed       0.2 − g / g − 0.8                                           yes
Holding(o)                        +0.5 if o is held by this agent, −0.5 otherwise              no
On(o, place)                      min(r_xy − ‖Δxy‖, 2.5 cm − |Δz|) between o's centre and      yes
                                  where it rests on the place (r_xy: grill 6 cm, bun 3 cm,
                                  stand 4 cm, serving spot 5 cm)
Over(ketchup, bun)                4 cm · (1 − ‖(Δx / 4 cm, Δy / 4 cm, (h − 9 cm) / 6 cm)‖), h   yes
                                  the bottle's bottom above the bun's top: inside the
                                  ellipsoid 3–15 cm above the bun, 4 cm in radius
SwitchOn                          (angle − π/6) / (π/6), clamped to [−1, 1]                    yes
Cooked                            (cook_time − T + ½) / T, clamped to [−1, 1]                  no
KetchupApplied                    (ketchup_time − k + ½) / k, clamped to [−1, 1]               no
HotDogReady                       hotdog_ready − ½                                             no
CustomerPresent                   min over the serve rectangle's edges of the green plate's    no
                                  signed distance to it
SafeBox(f), f ∈ xmin … zmax       signed distance of p to face f of the agent's safe box       yes
AwayFromGrill                     min(a)·(‖(p − c)/a‖ − 1), the grill's collision ellipsoid    yes
InReach                           R − ‖p − shoulder‖: within the sphere where the arm follows  yes
                                  its commands (`Layout.reach`)
Apart                             the two robots' forearms' distance − 15 cm (a forearm: the   yes
                                  segment from the grip site to the wrist, `Layout.forearm`)
================================  =========================================================  ==========
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace

import torch

from tltl_bench.envs.kitchen.layout import AGENTS, FACES, OBJECTS, Layout
from tltl_bench.envs.kitchen.state import KitchenState
from tltl_bench.logic.ast import format_key, parse_key
from tltl_bench.util import compiled

BOUND = 2.0

Family = Callable[["PredicateLibrary", KitchenState, str, Sequence[tuple[str, ...]]], torch.Tensor]


@dataclass(frozen=True)
class PredicateFamily:
    """A predicate name with its parameters, domain, actionability and batched function.

    Attributes:
        name: the predicate's name in spec files.
        params: parameter names (its arity).
        domain: every allowed argument tuple.
        actionable: the agent can raise its value.
        fn: ``fn(library, state, agent, args_list) -> (N, len(args_list))``.
        grad: optional, ``grad(library, state, agent, args_list) -> (N, len(args_list), 4)``: the exact
            derivatives by z = (Δp, g'), the agent's end-effector displacement (which what it holds
            shares) and its gripper (see `linearize.linearize_plan`); without it they are taken by central differences.
        couples: the value reads the other robot's end effector, so it also depends on the other
            robot's action (its Jacobian has columns for both; `linearize_joint`). The shield keeps
            such a barrier with one QP over both robots' actions.
    """

    name: str
    params: tuple[str, ...]
    domain: tuple[tuple[str, ...], ...]
    actionable: bool
    fn: Family
    grad: Family | None = None
    couples: bool = False


FAMILIES: dict[str, PredicateFamily] = {}


def family(
    name: str, params: tuple[str, ...] = (), domain=((),), actionable: bool = True, couples: bool = False
):
    """Register a predicate family (a decorator)."""

    def wrap(fn: Family) -> Family:
        FAMILIES[name] = PredicateFamily(
            name, params, tuple(tuple(d) for d in domain), actionable, fn, couples=couples
        )
        return fn

    return wrap


def gradient(name: str):
    """Register the exact z-derivatives of family `name` (a decorator; see `PredicateFamily.grad`)."""

    def wrap(fn: Family) -> Family:
        FAMILIES[name] = replace(FAMILIES[name], grad=fn)
        return fn

    return wrap


def all_keys() -> tuple[str, ...]:
    """Every predicate instance of the library."""
    return tuple(format_key(f.name, args) for f in FAMILIES.values() for args in f.domain)


def is_actionable(key: str) -> bool:
    return FAMILIES[parse_key(key)[0]].actionable


class PredicateLibrary:
    """The predicates of the kitchen with its geometry, evaluated in batches.

    Args:
        layout: the kitchen's geometry and timing.
        homes: each agent's home position (its end effector at the initial pose).
        dtype: the tensors' dtype.
    """

    def __init__(self, layout: Layout, homes: Mapping[str, Sequence[float]], dtype=torch.float32) -> None:
        self.layout = layout
        self.dtype = dtype
        t = lambda v: torch.tensor(v, dtype=dtype)  # noqa: E731
        self.home = {a: t(list(homes[a])) for a in AGENTS}
        self.box_lo = {a: t(layout.safe_box[a].lo) for a in AGENTS}
        self.box_hi = {a: t(layout.safe_box[a].hi) for a in AGENTS}
        off, axes = layout.grill_ellipsoid
        self.grill_c = t([layout.grill_pos[i] + off[i] for i in range(3)])
        self.grill_axes = t(axes)
        self.grill_scale = float(min(axes))
        self.grill_rest = t(layout.grill_centre)
        self.serve_rest = t([*layout.serve_spot, layout.plate_z])
        self.serve_c = t(layout.serve_centre)
        self.serve_half = t(layout.serve_half)
        self.obj_index = {o: i for i, o in enumerate(OBJECTS)}
        self.red_rim = t([layout.plate_radius - 0.01, 0.0, 0.036])
        self.on_bun = t([0.0, 0.0, layout.bun_half[2] + layout.sausage_radius])
        self.forearm = {a: t(list(layout.forearm[a])) for a in AGENTS}
        self.shoulder = {a: t(list(r[0])) for a, r in layout.reach.items() if r is not None}
        self.forearm_sq = {a: float(v @ v) for a, v in self.forearm.items()}
        self.forearm_dot = {
            (a, b): float(v @ w) for a, v in self.forearm.items() for b, w in self.forearm.items()
        }
        self._constants: dict[object, torch.Tensor] = {}
        self._tiles: dict[object, torch.Tensor] = {}

    def constant(self, key, values: Callable[[], list], dtype: torch.dtype | None = None) -> torch.Tensor:
        """A small constant tensor of a family (radii, indices), made once per `key`."""
        t = self._constants.get(key)
        if t is None:
            t = self._constants.setdefault(key, torch.tensor(values(), dtype=dtype or self.dtype))
        return t

    def tiled(self, key, value: torch.Tensor, n: int) -> torch.Tensor:
        """(n, *value.shape) the constant `value` repeated down n rows, contiguous (kept per `key`).

        An elementwise op of a contiguous (N, 3) tensor with a (3,) constant runs as N loops of 3 on
        the CPU; with the constant repeated to (N, 3) it runs as one loop of 3N, several times faster.
        The same numbers either way. The rows are kept for the largest n asked, and a smaller n is a view of them.
        """
        rows = self._tiles.get(key)
        if rows is None or rows.shape[0] < n:
            rows = self._tiles[key] = value.expand(n, *value.shape).contiguous()
        return rows[:n]

    def plan(self, keys: Sequence[str]) -> PredicatePlan:
        """An evaluator of `keys`, in that order (raises KeyError naming an unknown instance)."""
        return PredicatePlan(self, keys)

    def evaluate(self, state: KitchenState, agent: str, keys: Sequence[str]) -> torch.Tensor:
        """(N, len(keys)) the predicates' values for `agent` (builds a plan; reuse `plan` in loops)."""
        return self.plan(keys)(state, agent)


class PredicatePlan:
    """The predicates `keys` grouped by family: one batched call per family, then one column gather."""

    def __init__(self, library: PredicateLibrary, keys: Sequence[str]) -> None:
        self.library = library
        self.keys = tuple(keys)
        groups: dict[str, list[tuple[str, ...]]] = {}
        where: list[tuple[str, int]] = []
        for key in self.keys:
            name, args = parse_key(key)
            fam = FAMILIES.get(name)
            if fam is None or args not in fam.domain:
                known = ", ".join(all_keys())
                raise KeyError(f"the kitchen has no predicate {key!r}; it has: {known}")
            group = groups.setdefault(name, [])
            if args not in group:
                group.append(args)
            where.append((name, group.index(args)))
        self.groups = [(FAMILIES[n], tuple(a)) for n, a in groups.items()]
        offset, start = 0, {}
        for fam, args in self.groups:
            start[fam.name] = offset
            offset += len(args)
        self.columns = torch.tensor([start[n] + i for n, i in where], dtype=torch.long)
        # Keys listed family by family (sorted keys are) need no gather after the families' columns.
        self._permuted = self.columns.tolist() != list(range(offset))
        # (P,) which columns have exact derivatives (`PredicateFamily.grad`)
        self.exact = torch.tensor([FAMILIES[n].grad is not None for n, _ in where], dtype=torch.bool)
        self.actionable = tuple(FAMILIES[parse_key(k)[0]].actionable for k in self.keys)
        self._subplans: dict[tuple[int, ...], PredicatePlan] = {}

    def subplan(self, columns: torch.Tensor) -> PredicatePlan:
        """The plan of the predicates in `columns` (positions in `keys`), in that order (cached)."""
        key = compiled.key_of(columns)
        sub = self._subplans.get(key)
        if sub is None:
            sub = self._subplans.setdefault(key, PredicatePlan(self.library, [self.keys[i] for i in key]))
        return sub

    def __call__(self, state: KitchenState, agent: str) -> torch.Tensor:
        # The families' columns are joined as rows of a (P, N) tensor, then clamped into the (N, P)
        # result in one pass. Joining (N, k) pieces side by side copies k numbers per environment and
        # piece; joining them as rows copies each piece's rows whole (the families with several
        # columns compute them as rows, see `reached`).
        parts = [fam.fn(self.library, state, agent, args) for fam, args in self.groups]
        if torch.is_grad_enabled() and any(part.requires_grad for part in parts):
            # `out=` does not differentiate; this graph is the one autograd has always walked
            values = torch.cat(parts, dim=1) if len(parts) > 1 else parts[0]
            return values.index_select(1, self.columns).clamp(-BOUND, BOUND)
        rows = torch.cat([part.t() for part in parts]) if len(parts) > 1 else parts[0].t()
        if self._permuted:
            rows = rows.index_select(0, self.columns)
        out = torch.empty(rows.shape[1], rows.shape[0], dtype=rows.dtype, device=rows.device)
        return torch.clamp(rows.t(), -BOUND, BOUND, out=out)

    @property
    def exact_gradient(self) -> bool:
        """Every family of the plan has exact derivatives (`PredicateFamily.grad`)."""
        return all(fam.grad is not None for fam, _ in self.groups)

    def gradient(self, state: KitchenState, agent: str, values: torch.Tensor | None = None) -> torch.Tensor:
        """(N, P, 4) the exact derivatives of the (clamped) values by z = (Δp, g'); needs
        `exact_gradient`. Where a value is clamped at ±`BOUND` its derivative is 0 (`values`: the plan's
        values at `state`, if known)."""
        parts = [fam.grad(self.library, state, agent, args) for fam, args in self.groups]
        if len(parts) > 1:
            grads = torch.cat(parts, dim=1)
            if self._permuted:
                grads = grads.index_select(1, self.columns)
        else:  # a copy: a family may return a view (of a constant, of the state)
            grads = parts[0].index_select(1, self.columns)
        values = self(state, agent) if values is None else values
        if values.numel() == 0:
            return grads
        if not compiled.tensor_route(values):  # the tensor route multiplies by ones rather than read back
            low, high = torch.aminmax(values)  # one pass: usually no value is clamped
            if low.item() > -BOUND and high.item() < BOUND:
                return grads
        return grads * (values.abs() < BOUND).unsqueeze(-1)


# -- geometry helpers -----------------------------------------------------------------------------------
def _z_axis(quat: torch.Tensor) -> torch.Tensor:
    """(..., 3) the body z axis of unit quaternions (w, x, y, z)."""
    w, x, y, z = quat.unbind(-1)
    return torch.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], dim=-1)


def _other(agent: str) -> str:
    return AGENTS[1 - AGENTS.index(agent)]


def _point(lib: PredicateLibrary, state: KitchenState, agent: str, target: str) -> torch.Tensor:
    if target == "home":
        return lib.home[agent].expand(state.num_envs, 3)
    if target == "switch":
        return state.knob_pos
    if target == "sausage":
        return state.obj("sausage")
    if target == "ketchup":  # the neck: 3 cm above the centre along the bottle's axis
        k = lib.obj_index["ketchup"]
        return state.obj_pos[:, k] + 0.03 * _z_axis(state.obj_quat[:, k])
    if target == "red":  # the rim on Baxter's side (+x), just above the plate
        return state.obj("red") + lib.red_rim
    raise KeyError(target)


# -- the families -------------------------------------------------------------------------------------
@family("Reached", ("target",), domain=[("sausage",), ("ketchup",), ("switch",), ("red",), ("home",)])
def reached(lib, state, agent, args):
    # Target by target (M, N, 3), not environment by environment (N, M, 3): the end effector then
    # broadcasts over the leading axis and the stack copies whole (N, 3) blocks, both fast on the CPU.
    p = state.eef_pos[agent]
    targets = torch.stack([_point(lib, state, agent, a[0]) for a in args])  # (M, N, 3)
    radius = lib.constant(
        ("reach-rows", args),
        lambda: [[lib.layout.home_radius if a[0] == "home" else lib.layout.reach_radius] for a in args],
    )
    return (radius - torch.linalg.vector_norm(targets - p, dim=-1)).t()


@family("GripperOpen")
def gripper_open(lib, state, agent, args):
    return (0.2 - state.gripper[agent])[:, None]


@family("GripperClosed")
def gripper_closed(lib, state, agent, args):
    return (state.gripper[agent] - 0.8)[:, None]


@family("Holding", ("object",), domain=[("sausage",), ("ketchup",), ("red",)], actionable=False)
def holding(lib, state, agent, args):
    idx = lib.constant(("held-rows", args), lambda: [[lib.obj_index[a[0]]] for a in args], torch.long)
    return torch.where(idx == state.held[agent], 0.5, -0.5).to(lib.dtype).t()  # as rows: (M, N)


_ON_RADIUS = {"grill": 0.06, "bun": 0.03, "stand": 0.04, "serve": 0.05}
_ON_TOL_Z = 0.025


def _rest(lib: PredicateLibrary, state: KitchenState, obj: str, place: str) -> torch.Tensor:
    """(N, 3) where the centre of `obj` is when it rests on `place`."""
    n = state.num_envs
    if place == "grill":
        return lib.grill_rest.expand(n, 3)
    if place == "bun":
        return state.obj("bun") + lib.on_bun
    if place == "stand":
        return state.stand_pos
    if place == "serve":
        return lib.serve_rest.expand(n, 3)
    raise KeyError(place)


@family("On", ("object", "place"), domain=[("sausage", "grill"), ("sausage", "bun"), ("ketchup", "stand"), ("red", "serve")])  # fmt: skip
def on(lib, state, agent, args):
    obj = torch.stack([state.obj(o) for o, _ in args])  # (M, N, 3), as in `reached`
    rest = torch.stack([_rest(lib, state, o, p) for o, p in args])
    d = obj - rest
    r = lib.constant(("on-rows", args), lambda: [[_ON_RADIUS[p]] for _, p in args])
    xy = r - torch.linalg.vector_norm(d[..., :2], dim=-1)
    z = _ON_TOL_Z - d[..., 2].abs()
    return torch.minimum(xy, z).t()


_OVER_RADIUS, _OVER_LOW, _OVER_HIGH = 0.04, 0.03, 0.15
"""Over(ketchup, bun): the bottle's bottom 3–15 cm above the bun's top, its axis within 4 cm of the
bun's centre: the ellipsoid with those extents. One term, not a min of three, so that its gradient
(the ellipsoid's inward normal) points into the region from every side at once."""


def _over_offset(lib, state) -> torch.Tensor:
    """(N, 3) the bottle's offset from the middle of the region over the bun, in the region's semi-axes."""
    lay = lib.layout
    bottle, bun = state.obj("ketchup"), state.obj("bun")
    h = (bottle[:, 2] - lay.ketchup_half_height) - (bun[:, 2] + lay.bun_half[2])
    mid, half = (_OVER_LOW + _OVER_HIGH) / 2, (_OVER_HIGH - _OVER_LOW) / 2
    return torch.stack(
        [
            (bottle[:, 0] - bun[:, 0]) / _OVER_RADIUS,
            (bottle[:, 1] - bun[:, 1]) / _OVER_RADIUS,
            (h - mid) / half,
        ],
        dim=1,
    )


@family("Over", ("object", "place"), domain=[("ketchup", "bun")])
def over(lib, state, agent, args):
    u = _over_offset(lib, state)
    return (_OVER_RADIUS * (1 - torch.linalg.vector_norm(u, dim=1)))[:, None]


@family("SwitchOn")
def switch_on(lib, state, agent, args):
    thr = lib.layout.switch_threshold
    return ((state.switch_angle - thr) / thr).clamp(-1.0, 1.0)[:, None]


def _progress(time: torch.Tensor, total: int) -> torch.Tensor:
    return ((time - total + 0.5) / total).clamp(-1.0, 1.0)[:, None]


@family("Cooked", actionable=False)
def cooked(lib, state, agent, args):
    return _progress(state.cook_time, lib.layout.cook_steps)


@family("KetchupApplied", actionable=False)
def ketchup_applied(lib, state, agent, args):
    return _progress(state.ketchup_time, lib.layout.ketchup_steps)


@family("HotDogReady", actionable=False)
def hotdog_ready(lib, state, agent, args):
    return (state.hotdog_ready - 0.5)[:, None]


@family("CustomerPresent", actionable=False)
def customer_present(lib, state, agent, args):
    d = lib.serve_half - (state.obj("green")[:, :2] - lib.serve_c).abs()
    return d.amin(dim=1, keepdim=True)


@family("SafeBox", ("face",), domain=[(f,) for f in FACES])
def safe_box(lib, state, agent, args):
    # Face f of axis i: p_i − lo_i (a min face) or hi_i − p_i (a max face), written sign·p_i + offset
    # with sign = ±1 and offset = −lo_i or hi_i: the product is exact, so the sum is the difference
    # to the bit, and the faces are computed as rows (M, N) in two operations.
    p = state.eef_pos[agent]
    lo, hi = lib.box_lo[agent], lib.box_hi[agent]
    faces = [("xyz".index(f[0]), f.endswith("min")) for (f,) in args]  # (axis, a min face)
    offsets = lambda: [[-float(lo[i]) if low else float(hi[i])] for i, low in faces]  # noqa: E731
    rows = lib.constant(("box-rows", args), lambda: [i for i, _ in faces], torch.long)
    sign = lib.constant(("box-sign", args), lambda: [[1.0 if low else -1.0] for _, low in faces])
    offset = lib.constant(("box-offset", agent, args), offsets)
    return torch.addcmul(offset, p.t().index_select(0, rows), sign).t()


def _grill_frame(lib: PredicateLibrary, p: torch.Tensor) -> torch.Tensor:
    """(N, 3) (p − c)/a: p in the frame of the grill's ellipsoid (centre c, semi-axes a)."""
    n = p.shape[0]
    return (p - lib.tiled("grill-c", lib.grill_c, n)) / lib.tiled("grill-axes", lib.grill_axes, n)


@family("InReach")
def in_reach(lib, state, agent, args):
    reach = lib.layout.reach.get(agent)
    if reach is None:  # an arm that follows its commands over its whole safe box
        return torch.full((state.num_envs, 1), BOUND, dtype=lib.dtype)
    d = state.eef_pos[agent] - lib.tiled(("shoulder", agent), lib.shoulder[agent], state.num_envs)
    return (reach[1] - torch.linalg.vector_norm(d, dim=1))[:, None]


@family("AwayFromGrill")
def away_from_grill(lib, state, agent, args):
    e = _grill_frame(lib, state.eef_pos[agent])
    return (lib.grill_scale * (torch.linalg.vector_norm(e, dim=1) - 1.0))[:, None]


def forearm_gap(lib: PredicateLibrary, state: KitchenState, agent: str) -> torch.Tensor:
    """(N, 3) the vector between the nearest points of the two robots' forearms, from the other's to
    `agent`'s.

    A robot's forearm is the segment from its grip site to its wrist, `Layout.forearm` (the wrist in the
    grip site's held orientation: every benchmark kitchen holds it). It is a function of the two end
    effectors alone, so the shield's model predicts it as exactly as it does them, and the derivative of
    the gap's length by either end effector's displacement is ± the unit vector of this difference. The
    nearest points are those of two segments (Ericson, *Real-Time Collision Detection*, 5.1.9), for
    every environment at once."""
    other = _other(agent)
    p1, p2 = state.eef_pos[agent], state.eef_pos[other]
    n = p1.shape[0]
    d1 = lib.tiled(("forearm", agent), lib.forearm[agent], n)
    d2 = lib.tiled(("forearm", other), lib.forearm[other], n)
    a, e = lib.forearm_sq[agent], lib.forearm_sq[other]
    b = lib.forearm_dot[agent, other]
    r = p1 - p2
    c, f = (r * d1).sum(1), (r * d2).sum(1)
    denom = a * e - b * b  # > 0: the two forearms are not parallel
    s = ((b * f - c * e) / denom).clamp(0.0, 1.0)
    t = (b * s + f) / e
    s = torch.where(t < 0, (-c / a).clamp(0.0, 1.0), torch.where(t > 1, ((b - c) / a).clamp(0.0, 1.0), s))
    t = t.clamp(0.0, 1.0)
    return torch.addcmul(torch.addcmul(r, s[:, None], d1), t[:, None], d2, value=-1.0)


@family("Apart", couples=True)
def apart(lib, state, agent, args):
    gap = forearm_gap(lib, state, agent)
    return (torch.linalg.vector_norm(gap, dim=1) - lib.layout.apart_margin)[:, None]


# -- exact derivatives by z = (Δp, g') (the agent's end effector moves, with what it holds) --------------
def _zeros_grad(state: KitchenState, k: int, dtype: torch.dtype) -> torch.Tensor:
    return torch.zeros(state.num_envs, k, 4, dtype=dtype)


def _unit(v: torch.Tensor) -> torch.Tensor:
    """v / ‖v‖ along the last axis (0 where v = 0)."""
    norm = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    unit = v / norm.clamp_min(1e-12)
    if compiled.tensor_route(norm):  # no value read back: the select, the same numbers
        return torch.where(norm > 0, unit, 0.0)
    if norm.numel() and norm.amin().item() > 0:  # the usual case: one reduction, not a broadcast select
        return unit
    return torch.where(norm > 0, unit, 0.0)


@gradient("Reached")
def _reached_grad(lib, state, agent, args):
    p = state.eef_pos[agent]
    targets = torch.stack([_point(lib, state, agent, a[0]) for a in args], dim=1)  # (N, M, 3)
    g = _zeros_grad(state, len(args), lib.dtype)
    # radius − ‖t − p‖: the derivative by p is the unit vector towards t; a target the agent holds
    # moves with its hand (0). The switch and home stay put.
    idx = lib.constant(("reach-obj", args), lambda: [lib.obj_index.get(a[0], -1) for a in args], torch.long)
    held = state.attached[agent].index_select(1, idx.clamp(min=0)) * (idx >= 0)
    g[..., :3] = _unit(targets - p[:, None, :]) * (1.0 - held).unsqueeze(-1)
    return g


@gradient("GripperOpen")
def _gripper_open_grad(lib, state, agent, args):
    g = _zeros_grad(state, 1, lib.dtype)
    g[..., 3] = -1.0
    return g


@gradient("GripperClosed")
def _gripper_closed_grad(lib, state, agent, args):
    g = _zeros_grad(state, 1, lib.dtype)
    g[..., 3] = 1.0
    return g


@gradient("SafeBox")
def _safe_box_grad(lib, state, agent, args):
    order = {"xmin": (0, 1.0), "ymin": (1, 1.0), "zmin": (2, 1.0), "xmax": (0, -1.0), "ymax": (1, -1.0), "zmax": (2, -1.0)}  # fmt: skip
    rows = lib.constant(("box-grad", args), lambda: [[order[a[0]][1] * (k == order[a[0]][0]) for k in range(4)] for a in args])  # fmt: skip
    return rows.expand(state.num_envs, len(args), 4)


@gradient("InReach")
def _in_reach_grad(lib, state, agent, args):
    g = _zeros_grad(state, 1, lib.dtype)
    if agent in lib.shoulder:
        g[:, 0, :3] = -_unit(
            state.eef_pos[agent] - lib.tiled(("shoulder", agent), lib.shoulder[agent], state.num_envs)
        )
    return g


@gradient("AwayFromGrill")
def _away_from_grill_grad(lib, state, agent, args):
    e = _grill_frame(lib, state.eef_pos[agent])
    g = _zeros_grad(state, 1, lib.dtype)
    g[:, 0, :3] = lib.grill_scale * _unit(e) / lib.tiled("grill-axes", lib.grill_axes, len(e))
    return g


@gradient("Apart")
def _apart_grad(lib, state, agent, args):
    g = _zeros_grad(state, 1, lib.dtype)
    g[:, 0, :3] = _unit(forearm_gap(lib, state, agent))
    return g


@gradient("On")
def _on_grad(lib, state, agent, args):
    # min(r − ‖Δxy‖, tol − |Δz|) of the object's centre against its rest: the object moves with the
    # hand that holds it (the rest pose never does), so the derivative by Δp is that of the smaller
    # term where the agent holds the object, and 0 where it does not.
    obj = torch.stack([state.obj(o) for o, _ in args], dim=1)  # (N, M, 3)
    rest = torch.stack([_rest(lib, state, o, p) for o, p in args], dim=1)
    d = obj - rest
    r = torch.tensor([_ON_RADIUS[p] for _, p in args], dtype=lib.dtype)
    xy = r - torch.linalg.vector_norm(d[..., :2], dim=-1)
    z = _ON_TOL_Z - d[..., 2].abs()
    idx = lib.constant(("on-obj", args), lambda: [lib.obj_index[o] for o, _ in args], torch.long)
    held = state.attached[agent].index_select(1, idx).unsqueeze(-1)  # (N, M, 1)
    g = _zeros_grad(state, len(args), lib.dtype)
    by_xy = torch.cat([-_unit(d[..., :2]), torch.zeros_like(d[..., :1])], dim=-1)
    by_z = torch.cat([torch.zeros_like(d[..., :2]), -torch.sign(d[..., 2:])], dim=-1)
    g[..., :3] = torch.where((xy <= z).unsqueeze(-1), by_xy, by_z) * held
    return g


@gradient("Over")
def _over_grad(lib, state, agent, args):
    # r · (1 − ‖u‖), u the bottle's offset scaled by the region's semi-axes: as for On, it moves only
    # with the hand that holds the bottle.
    u = _over_offset(lib, state)
    half = (_OVER_HIGH - _OVER_LOW) / 2
    scale = torch.tensor([1 / _OVER_RADIUS, 1 / _OVER_RADIUS, 1 / half], dtype=lib.dtype)
    held = state.attached[agent][:, lib.obj_index["ketchup"]][:, None]
    g = _zeros_grad(state, 1, lib.dtype)
    g[:, 0, :3] = -_OVER_RADIUS * _unit(u) * scale * held
    return g


@gradient("SwitchOn")
def _switch_on_grad(lib, state, agent, args):
    # The switch turns by the grasp rule, not with the end effector's displacement: 0.
    return _zeros_grad(state, 1, lib.dtype)
