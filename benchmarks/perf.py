"""The committed record of a benchmark run: ``results/perf/<benchmark>.json``.

Each file holds the command that made it, the machine (CPU model, cores, torch threads), the package
versions, the commit and the fingerprint of the package and task files it timed
(`tltl_bench.bench.records.fingerprint`), and per figure the median, min and max over its repeats (each repeat at least
`MIN_REPEAT_SECONDS` long) with the samples themselves. Figures the README quotes are marked
``quoted``: `tests/test_perf_files.py` checks that the README's Performance section gives each of them
as the file has it (`quoted_text`).
"""

from __future__ import annotations

import os
import platform
import shlex
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PERF = ROOT / "results" / "perf"
MIN_REPEAT_SECONDS = 1.0


def cpu_model() -> str | None:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or None


def rate(fn: Callable[[], int], min_seconds: float = MIN_REPEAT_SECONDS) -> float:
    """One repeat: call `fn` (it returns the units it did, e.g. frames) until at least `min_seconds`
    have passed; units per second."""
    units, start = 0, time.perf_counter()
    while True:
        units += fn()
        elapsed = time.perf_counter() - start
        if elapsed >= min_seconds:
            return units / elapsed


def figure(samples: list[float], unit: str, quoted: bool = False, **extra) -> dict:
    """A figure from its repeats: median, min, max, their count and the samples."""
    return {
        "unit": unit,
        "median": statistics.median(samples),
        "min": min(samples),
        "max": max(samples),
        "repeats": len(samples),
        "samples": samples,
        "quoted": quoted,
        **extra,
    }


def quoted_text(fig: dict) -> str:
    """How the README gives a quoted figure: its median, rounded as its unit is (``12,345`` for a rate,
    ``3.4×`` for a ratio)."""
    if fig["unit"] == "ratio":
        return f"{fig['median']:.2f}×"
    if fig["unit"] == "ms":
        return f"{fig['median']:.2f} ms"
    if fig["unit"] == "s":
        return f"{fig['median']:.2f} s"
    if fig["unit"] == "µs":
        return f"{fig['median']:.1f} µs"
    return f"{fig['median']:,.0f}"


def write(
    benchmark: str, figures: dict[str, dict], threads: int, notes: str = "", out: Path | None = None
) -> Path:
    """Write ``results/perf/<benchmark>.json`` (or `out`)."""
    sys.path.insert(0, str(ROOT))
    from tltl_bench.bench.records import commit, fingerprint, versions, write_json_atomic

    path = out or PERF / f"{benchmark}.json"
    write_json_atomic(path, {
        "benchmark": benchmark,
        "command": " ".join(shlex.quote(a) for a in [Path(sys.argv[0]).name, *sys.argv[1:]]),
        "commit": commit(),
        "code": {k: v for k, v in fingerprint("").items() if k != "method"},
        "made": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "machine": {"cpu": cpu_model(), "cores": os.cpu_count(), "torch_threads": threads,
                    "system": f"{platform.system()} {platform.machine()}"},
        "versions": versions(),
        "notes": notes,
        "figures": figures,
    })  # fmt: skip
    return path
