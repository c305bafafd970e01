"""The tensor route (a GPU's: `tltl_bench.util.compiled.route`) against the compiled loops, on the CPU.

The tensor route runs every step as batched tensor formulas with no value read back to the host. Forced
on the CPU (`compiled.forced("tensor")`) it must give what the compiled loops give: the FSPA step and
reward, the shield's barrier test and the world's step bit for bit, the QP's corrections to the solver's
tolerance; and no step may read a value back (`HostSyncs`).
"""

from __future__ import annotations

import pytest
import torch

from tltl_bench.algos.ppo import PPOConfig
from tltl_bench.envs import make
from tltl_bench.envs.kitchen.expert import KitchenExpert
from tltl_bench.util import compiled
from tltl_bench.util.syncs import HostSyncs


def _same_bits(x: torch.Tensor, y: torch.Tensor, what: str) -> None:
    """x and y equal entry by entry, NaN where NaN, with the same sign of every zero."""
    assert x.dtype == y.dtype and x.shape == y.shape, (what, x.dtype, y.dtype, x.shape, y.shape)
    if x.dtype.is_floating_point:
        same = (x == y) | (x.isnan() & y.isnan())
        same &= torch.signbit(x) == torch.signbit(y)
    else:
        same = x == y
    bad = torch.nonzero(~same.reshape(len(x), -1).all(dim=1)).flatten()
    assert len(bad) == 0, f"{what}: rows {bad[:5].tolist()} differ: {x[bad[:3]]} vs {y[bad[:3]]}"


def _random_values(n: int, p: int, seed: int) -> torch.Tensor:
    """Predicate values with the awkward cases: zeros of both signs, NaN, ±inf, ties."""
    g = torch.Generator().manual_seed(seed)
    v = torch.randn(n, p, generator=g).round(decimals=1)  # ties
    for fill, share in (
        (0.0, 0.05),
        (-0.0, 0.05),
        (float("nan"), 0.01),
        (float("inf"), 0.01),
        (-float("inf"), 0.01),
    ):
        v[torch.rand(n, p, generator=g) < share] = fill
    return v


# -- the route itself ------------------------------------------------------------------------------------
def test_the_route_is_chosen_by_device_and_can_be_forced_on_the_cpu():
    assert compiled.route("cpu") == "compiled"
    assert compiled.route(torch.device("cuda")) == "tensor"
    with compiled.forced("tensor"):
        assert compiled.route("cpu") == "tensor" and compiled.tensor_route(torch.zeros(1))
        with compiled.forced("compiled"):
            assert compiled.route("cpu") == "compiled"
        assert compiled.route("cpu") == "tensor"
    assert compiled.route("cpu") == "compiled"
    with pytest.raises(ValueError, match="unknown route 'gpu'"), compiled.forced("gpu"):
        pass


def test_host_syncs_counts_what_reads_values_back():
    x = torch.randn(16)
    with HostSyncs() as syncs:
        torch.where(x > 0, x, 0.0).amin()  # none of these
        x.index_select(0, torch.arange(4))
    assert syncs.count == 0, syncs.report()
    with HostSyncs() as syncs:
        bool(x.any())
        x[x > 0]
        x.nonzero()
        x.tolist()
        torch.tensor([1.0, 2.0])
    assert syncs.count == 5, syncs.report()
    assert "boolean mask" in syncs.report() and "host data" in syncs.report()


def test_key_of_reads_an_index_tensor_once_on_the_tensor_route():
    cols = torch.tensor([3, 1, 4])
    assert compiled.key_of(cols) == (3, 1, 4)
    with compiled.forced("tensor"):
        assert compiled.key_of(cols) == (3, 1, 4)
        with HostSyncs() as syncs:
            assert compiled.key_of(cols) == (3, 1, 4)
        assert syncs.count == 0


def test_a_device_this_machine_lacks_is_refused_with_a_reason():
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA device"):
            make("nav2d-v0", device="cuda")
    with pytest.raises(ValueError, match="not a device torch knows"):
        make("nav2d-v0", device="gpu0")
    with pytest.raises(ValueError, match="'cpu' or 'cuda'"):
        make("nav2d-v0", device="meta")
    with pytest.raises(ValueError, match="torch device"):
        PPOConfig(frames=1, device="gpu0")
    assert make("nav2d-v0", device="cpu").device == torch.device("cpu")


# -- the FSPA step and reward ----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def kitchen():
    return make("cook_serve-v0", backend="path", num_envs=4)


@pytest.fixture(scope="module")
def nav2d():
    return make("nav2d-v0", num_envs=4)


@pytest.mark.parametrize("env", ["nav2d", "kitchen"])
def test_the_fspa_step_and_reward_are_the_compiled_ones_bit_for_bit(env, request):
    core = request.getfixturevalue(env)
    for k, agent in enumerate(core.agents):
        c = core.runtimes[agent].compiled
        values = _random_values(5000, len(c.predicates), seed=k)
        q = torch.randint(0, c.num_states, (5000,), generator=torch.Generator().manual_seed(k))
        action = torch.randn(5000, core.world.action_dim[agent])
        loops = c.advance(q, values, action)
        with compiled.forced("tensor"), HostSyncs() as syncs:
            tensors = c.advance(q, values, action)
        assert syncs.count == 0, syncs.report()
        (info_a, *steps_a), (info_b, *steps_b) = loops, tensors
        for name in ("reward", "waiting", "clause", "literal"):
            _same_bits(getattr(info_a, name), getattr(info_b, name), f"{agent} {name}")
        for x, y, name in zip(steps_a, steps_b, ("q_next", "edge")):
            _same_bits(x, y, f"{agent} {name}")


# -- the shield's barrier test ---------------------------------------------------------------------------
def test_the_shields_barrier_test_and_qp_rows_are_the_compiled_ones_bit_for_bit(kitchen):
    for k, agent in enumerate(kitchen.agents):
        shield = kitchen.runtimes[agent].shield
        assert shield._static
        c = shield.compiled
        n, p, a = 3000, len(c.predicates), kitchen.world.action_dim[agent]
        g = torch.Generator().manual_seed(10 + k)
        q = torch.randint(0, c.num_states, (n,), generator=g)
        values_t = _random_values(n, p, seed=20 + k)
        sub = _random_values(n, len(shield._used), seed=30 + k)
        action = torch.rand(n, a, generator=g) * 2.4 - 1.2  # some out of their bounds
        lb, ub = -1.0 - action, 1.0 - action
        rows = torch.randn(n, len(shield._used), a, generator=g)
        ix = torch.randperm(n, generator=g)[: n // 2]
        dims = torch.arange(a)
        for scale in (1.0, 0.5):
            loops = shield._test(q, values_t, sub, lb, ub, scale)
            with compiled.forced("tensor"), HostSyncs() as syncs:
                tensors = shield._test(q, values_t, sub, lb, ub, scale)
            assert syncs.count == 0, syncs.report()
            for x, y, name in zip(loops, tensors, ("h_t", "rhs", "need", "cbf_min")):
                _same_bits(x, y, f"{agent} {name} (scale {scale})")
        _h_t, rhs, _need, _ = loops
        for x, y, name in zip(
            shield._values(q, values_t), _forced_tensor(shield._values, q, values_t), ("h", "min")
        ):
            _same_bits(x, y, f"{agent} barrier values {name}")
        args = (ix, q, rows, dims, rhs, lb, ub, action)
        for x, y, name in zip(shield._assemble(*args), _forced_tensor(shield._assemble, *args),
                              ("G", "h", "sel", "lb", "ub", "hold")):  # fmt: skip
            _same_bits(x, y, f"{agent} assembled {name}")


def _forced_tensor(fn, *args):
    with compiled.forced("tensor"), HostSyncs() as syncs:
        out = fn(*args)
    assert syncs.count == 0, syncs.report()
    return out


# -- whole steps -----------------------------------------------------------------------------------------
def _pair(env_id: str, n: int, **options):
    """The same environment twice, on the compiled and on the tensor route."""
    loops = make(env_id, num_envs=n, **options)
    with compiled.forced("tensor"):
        tensors = make(env_id, num_envs=n, **options)
    return loops, tensors


def _compare_steps(outs_a, outs_b, t: int, exact: bool) -> None:
    obs_a, rew_a, term_a, trunc_a, info_a = outs_a
    obs_b, rew_b, term_b, trunc_b, info_b = outs_b
    for agent in obs_a:
        for name, x, y in (("observation", obs_a, obs_b), ("reward", rew_a, rew_b),
                           ("terminated", term_a, term_b), ("truncated", trunc_a, trunc_b)):  # fmt: skip
            if exact:
                _same_bits(x[agent], y[agent], f"step {t} {agent} {name}")
            else:
                torch.testing.assert_close(
                    x[agent], y[agent], atol=2e-4, rtol=1e-4, msg=f"step {t} {agent} {name}"
                )
        fields = ["fspa_state", "accepted", "violated", "waiting", "reward_clause", "reward_literal"]
        if exact:
            fields += ["cbf_min", "shield_correction", "shield_intervened", "shield_fallback"]
        for name in fields:
            _same_bits(getattr(info_a[agent], name), getattr(info_b[agent], name), f"step {t} {agent} {name}")


def _carry_on_from(a, b) -> None:
    """Put core `b` in core `a`'s state (world, automata, clocks): with the shield on the two routes'
    corrections agree to the QP's tolerance only, so each step is compared from the same state."""
    if hasattr(a.world, "snapshot"):
        b.world.restore(torch.ones(a.num_envs, dtype=torch.bool), a.world.snapshot())
    else:
        b.world.set_state(a.world.get_state())
    b.q, b.values, b.done = dict(a.q), dict(a.values), dict(a.done)
    b.t, b._lag = a.t.clone(), dict(a._lag)


def test_nav2d_steps_are_the_same_on_both_routes_and_read_nothing_back():
    for shield, steps in ((False, 40), (True, 15)):
        a, b = _pair("nav2d-v0", 32, shield=shield)
        a.reset(seed=5)
        with compiled.forced("tensor"):
            b.reset(seed=5)
        g = torch.Generator().manual_seed(5)
        for t in range(steps):
            act = {"robot": torch.rand(32, 2, generator=g) * 2 - 1}  # the shield corrects many
            out_a = a.step(act)
            with compiled.forced("tensor"), HostSyncs() as syncs:
                out_b = b.step(act)
            assert syncs.count == 0 or t == 0, syncs.report()  # (the first step makes constants)
            _compare_steps(out_a, out_b, t, exact=not shield)
            if shield:
                _carry_on_from(a, b)


@pytest.mark.parametrize(
    "shield, starts, steps",
    # the tensor route's QPs are slow on a CPU (a fixed number of iterations of every method, for every
    # row): the shielded comparison is short here, and longer with --runslow
    [(False, 4, 25), (True, 1, 4), pytest.param(True, 3, 12, marks=pytest.mark.slow)],
)
def test_the_path_kitchens_steps_are_the_same_on_both_routes_and_read_nothing_back(shield, starts, steps):
    a, b = _pair("cook_serve-v0", 8, backend="path", shield=shield)
    expert = KitchenExpert(a, noise=0.3, seed=2)
    mid = {agent: torch.nonzero(~c.is_trap & ~c.accepting).flatten()
           for agent, c in ((x, a.runtimes[x].compiled) for x in a.agents)}  # fmt: skip
    g = torch.Generator().manual_seed(3)
    for start in range(starts):  # mid-task starts from the expert's bank: every rule gets its turn
        starts = {agent: s[torch.randint(len(s), (8,), generator=g)] for agent, s in mid.items()}
        a.reset(seed=start, initial_states=starts)
        with compiled.forced("tensor"):
            b.reset(seed=start, initial_states=starts)
        for t in range(steps):
            act = expert.actions()
            out_a = a.step(act)
            with compiled.forced("tensor"), HostSyncs() as syncs:
                out_b = b.step(act)
            # (the first step makes the world's constants, once: they are copies to the device)
            assert syncs.count == 0 or start == t == 0, syncs.report()
            _compare_steps(out_a, out_b, t, exact=not shield)
            if shield:
                _carry_on_from(a, b)
            else:
                sa, sb = a.world.get_state(), b.world.get_state()
                for name in (
                    "obj_pos",
                    "obj_quat",
                    "switch_angle",
                    "cook_time",
                    "ketchup_time",
                    "hotdog_ready",
                ):
                    _same_bits(getattr(sa, name), getattr(sb, name), f"start {start} step {t} {name}")


def test_the_pettingzoo_front_and_robosuite_stay_on_the_cpu():
    from tltl_bench.envs import make_parallel_env

    with pytest.raises(ValueError, match="PettingZoo front runs one environment on the CPU"):
        make_parallel_env("nav2d-v0", device="cuda")
    from tltl_bench.envs.kitchen.cook_serve import make_cook_serve

    # any device but the CPU, as make() sets it for a GPU
    with pytest.raises(ValueError, match="robosuite backend steps MuJoCo on the CPU"), torch.device("meta"):
        make_cook_serve(backend="robosuite")


def test_the_device_check_says_when_there_is_no_gpu(capsys):
    import importlib.util
    from pathlib import Path

    if torch.cuda.is_available():
        pytest.skip("a GPU is here: the device check runs in full (benchmarks/device_check.py)")
    path = Path(__file__).resolve().parent.parent / "benchmarks" / "device_check.py"
    spec = importlib.util.spec_from_file_location("device_check", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.main([]) == 2
    assert "needs one" in capsys.readouterr().err
