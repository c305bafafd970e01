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
    for fill, share in ((0.0, 0.05), (-0.0, 0.05), (float("nan"), 0.01), (float("inf"), 0.01), (-float("inf"), 0.01)):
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
    with pytest.raises(ValueError, match="unknown route 'gpu'"):
        with compiled.forced("gpu"):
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
        h_t, rhs, _need, _ = loops
        for x, y, name in zip(shield._values(q, values_t), _forced_tensor(shield._values, q, values_t), ("h", "min")):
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
