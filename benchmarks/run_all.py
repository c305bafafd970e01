"""Run every speed benchmark (`benchmarks/bench_*.py`) and print their tables: `make perf`.

Each benchmark compares alternatives measured side by side in one run (ratios, not absolute targets),
because the machines that run this are shared and noisy.
"""

from __future__ import annotations

import importlib.util
import os
import platform
import sys
import time
from pathlib import Path

import torch


def main(argv: list[str]) -> int:
    # The workloads here are many small tensor operations, for which torch's intra-op threads cost more
    # than they give on a small machine (measured: 5-40x slower at 2 threads on 2 cores). TORCH_THREADS
    # overrides.
    torch.set_num_threads(int(os.environ.get("TORCH_THREADS", "1")))
    here = Path(__file__).resolve().parent
    only = set(argv)
    scripts = sorted(p for p in here.glob("bench_*.py") if not only or p.stem.removeprefix("bench_") in only)
    print(f"# tltl-bench perf — {platform.node()}, {platform.processor() or platform.machine()}, "
          f"python {platform.python_version()}, torch {torch.__version__}, {torch.get_num_threads()} threads\n")  # fmt: skip
    status = 0
    for path in scripts:
        spec = importlib.util.spec_from_file_location(path.stem, path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[path.stem] = module
        print(f"## {path.stem}\n")
        start = time.perf_counter()
        saved_argv = sys.argv
        sys.argv = [str(path)]  # each benchmark parses its own (empty) command line
        try:
            spec.loader.exec_module(module)
            module.main()
        except (Exception, SystemExit) as err:  # one broken benchmark should not hide the others
            print(f"FAILED: {type(err).__name__}: {err}")
            status = 1
        finally:
            sys.argv = saved_argv
        print(f"\n({path.name}: {time.perf_counter() - start:.1f} s)\n")
    return status


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
