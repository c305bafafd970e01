"""The device check: the tensor route on a GPU against the compiled loops on the CPU, then its figures.

Run on a machine with a CUDA device: ``PYTHONUNBUFFERED=1 python benchmarks/device_check.py [--out DIR]
[--quick]``. In about ten minutes on one GPU it

1. compares, on the same inputs, the GPU's tensor route with the CPU's compiled loops: the FSPA step
   and reward and the shield's barrier test bit for bit (mins, maxes, products by ±1 and differences:
   IEEE arithmetic, the same on both), the shield's QPs (`tltl_bench.qp.solve_batch`) to the solver's
   tolerance;
2. steps nav2d and the path kitchen on the GPU (`make(..., device="cuda")`) with the shield on under
   ``torch.cuda.set_sync_debug_mode("error")``: any host round trip in a step raises;
3. times the path kitchen at N = 4096, 16,384 and 65,536 (`bench_kitchen_path.py --device`) and full
   training (`bench_train.py --device`), writing their records with the card's name under
   ``results/perf/`` (and copies into ``--out``).

It prints what it checks as it goes and exits non-zero at the first difference. ``--quick`` runs the
checks and one size only.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tltl_bench.envs import make  # noqa: E402
from tltl_bench.qp import solve_batch  # noqa: E402


def _bits(x: torch.Tensor, y: torch.Tensor, what: str) -> None:
    x, y = x.cpu(), y.cpu()
    same = (x == y) | (x.isnan() & y.isnan()) if x.dtype.is_floating_point else x == y
    if x.dtype.is_floating_point:
        same &= torch.signbit(x) == torch.signbit(y)
    if not bool(same.all()):
        raise SystemExit(f"FAIL {what}: {int((~same).sum())} entries differ")
    print(f"ok   {what}: {x.numel():,} entries, bit for bit")


def _values(n: int, p: int, g: torch.Generator) -> torch.Tensor:
    v = torch.randn(n, p, generator=g).round(decimals=1)
    for fill, share in ((0.0, 0.05), (-0.0, 0.05), (float("nan"), 0.01), (float("inf"), 0.01)):
        v[torch.rand(n, p, generator=g) < share] = fill
    return v


def check_kernels(device: str) -> None:
    """The FSPA step, the barrier test and the QPs: the GPU's tensor route against the CPU's loops."""
    g = torch.Generator().manual_seed(0)
    for env_id, options in (("nav2d-v0", {}), ("cook_serve-v0", {"backend": "path"})):
        cpu, gpu = make(env_id, num_envs=4, **options), make(env_id, num_envs=4, device=device, **options)
        for agent in cpu.agents:
            c, d = cpu.runtimes[agent].compiled, gpu.runtimes[agent].compiled
            n = 20_000
            values, q = _values(n, len(c.predicates), g), torch.randint(0, c.num_states, (n,), generator=g)
            action = torch.randn(n, cpu.world.action_dim[agent], generator=g)
            (ia, qa, ea), (ib, qb, eb) = (
                c.advance(q, values, action),
                d.advance(q.to(device), values.to(device), action.to(device)),
            )
            for name in ("reward", "waiting", "clause", "literal"):
                _bits(getattr(ia, name), getattr(ib, name), f"{env_id} {agent} FSPA {name}")
            _bits(qa, qb, f"{env_id} {agent} FSPA next state")
            _bits(ea, eb, f"{env_id} {agent} FSPA edge")
            sa, sb = cpu.runtimes[agent].shield, gpu.runtimes[agent].shield
            if not sa._static:
                continue
            sub = _values(n, len(sa._used), g)
            act = torch.rand(n, cpu.world.action_dim[agent], generator=g) * 2.4 - 1.2
            lb, ub = -1.0 - act, 1.0 - act
            on = lambda *ts: [t.to(device) for t in ts]  # noqa: E731
            for x, y, name in zip(sa._test(q, values, sub, lb, ub), sb._test(*on(q, values, sub, lb, ub)),
                                  ("h_t", "rhs", "need", "cbf_min")):  # fmt: skip
                _bits(x, y, f"{env_id} {agent} barrier test {name}")
    # The shield's QPs, to the solver's tolerance
    B, m, k = 50_000, 12, 4
    G = torch.randn(B, m, k, generator=g, dtype=torch.float64)
    h = torch.randn(B, m, generator=g, dtype=torch.float64).abs() - 0.3
    lb, ub = (
        -torch.rand(B, k, generator=g, dtype=torch.float64) - 0.5,
        torch.rand(B, k, generator=g, dtype=torch.float64) + 0.5,
    )
    mask = torch.rand(B, m, generator=g) < 0.7
    a = solve_batch(G, h, lb, ub, mask=mask)
    b = solve_batch(G.to(device), h.to(device), lb.to(device), ub.to(device), mask=mask.to(device))
    _bits(a.feasible, b.feasible, "QP feasibility")
    both = a.feasible & b.feasible.cpu()
    err = float((a.x - b.x.cpu())[both].abs().max())
    if err > 1e-5:
        raise SystemExit(f"FAIL QP solutions differ by {err:.2e}")
    print(f"ok   QP solutions of {int(both.sum()):,} feasible problems within {err:.1e}")


def check_steps(device: str, steps: int = 20) -> None:
    """Whole steps on the GPU with the shield on: any host round trip raises."""
    for env_id, options in (("nav2d-v0", {}), ("cook_serve-v0", {"backend": "path"})):
        core = make(env_id, num_envs=4096, device=device, **options)
        core.reset(seed=0)
        with torch.device(device):
            acts = [
                {a: torch.rand(4096, core.world.action_dim[a]) * 2 - 1 for a in core.agents} for _ in range(4)
            ]
        core.step(acts[0])  # the first step makes the constants
        torch.cuda.synchronize(device)
        torch.cuda.set_sync_debug_mode("error")
        try:
            start = time.perf_counter()
            for t in range(steps):
                core.step(acts[t % len(acts)])
        finally:
            torch.cuda.set_sync_debug_mode("default")
        torch.cuda.synchronize(device)
        rate = 4096 * steps / (time.perf_counter() - start)
        print(
            f"ok   {env_id}: {steps} steps at N = 4096 on {device} with no host round trip ({rate:,.0f} env steps/s)"
        )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--out", type=Path, default=None, help="a folder for copies of the records")
    parser.add_argument("--quick", action="store_true", help="the checks and one size only")
    args = parser.parse_args(argv)
    if not torch.cuda.is_available():
        print("no CUDA device on this machine: the device check needs one", file=sys.stderr)
        return 2
    print(f"device: {args.device} ({torch.cuda.get_device_name(torch.device(args.device))})")
    check_kernels(args.device)
    check_steps(args.device)
    sizes = ["4096"] if args.quick else []
    bench = ROOT / "benchmarks"
    commands = [[sys.executable, str(bench / "bench_kitchen_path.py"), "--device", args.device,
                 *(["--sizes", *sizes] if sizes else [])]]  # fmt: skip
    if not args.quick:
        commands.append([sys.executable, str(bench / "bench_train.py"), "--device", args.device, "--rounds", "2",
                         "--out", str(ROOT / "results" / "perf" / "bench_train_device.json")])  # fmt: skip
    for command in commands:
        print("$", " ".join(command[1:]), flush=True)
        subprocess.run(command, check=True, cwd=ROOT)
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        for path in sorted((ROOT / "results" / "perf").glob("*device*.json")) + sorted(
            (ROOT / "results" / "perf").glob("bench_kitchen_path_*.json")
        ):
            shutil.copy(path, args.out / path.name)
    return 0


if __name__ == "__main__":
    sys.exit(main())
