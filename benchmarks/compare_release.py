"""This checkout against a reference release: the same bits, and the same speed (paired ratios).

``python benchmarks/compare_release.py [--against REF] [--size small|full] [--no-speed]`` extracts the
commit REF (default `REFERENCE`) with ``git archive`` into ``.cache/releases/REF`` and runs
`release_probe.py` in that tree and in this checkout, each in its own process: every probe's digests
must be equal (the first step that differs is named). Then it times the path kitchen's env step at
N = 4096 and the shielded robosuite kitchen's step, alternating the two trees (ABAB…), and reports the
median of the paired ratios (this checkout's time over the reference's; above 1 is slower).

`REFERENCE` is the release the code is compared with: the last commit whose numbers the current code is
meant to reproduce bit for bit. A change that is meant to change the numbers (a new rule, a fix) moves
it to that change's commit. ``results/perf/compare_release.json`` holds the last comparison; the
test `tests/test_release_identity.py` runs the small probes.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import perf

ROOT = Path(__file__).resolve().parent.parent
PROBE = Path(__file__).resolve().parent / "release_probe.py"
CACHE = ROOT / ".cache" / "releases"
REFERENCE = "30dc3f098342"
"""The release this code reproduces bit for bit (before the package was restructured: issue "One
kitchen, two backends")."""
SPEED_TOLERANCE = 0.05
"""How much slower (as a paired ratio) the path kitchen's and robosuite's steps may be."""


def resolve(ref: str) -> str:
    """The full commit id of `ref` in this checkout's history."""
    out = subprocess.run(["git", "rev-parse", "--verify", f"{ref}^{{commit}}"], cwd=ROOT, capture_output=True,
                         text=True)  # fmt: skip
    if out.returncode != 0:
        raise SystemExit(f"commit {ref!r} is not in this checkout's history (a shallow clone? `git fetch "
                         f"--unshallow`): {out.stderr.strip()}")  # fmt: skip
    return out.stdout.strip()


def extract(ref: str) -> Path:
    """The tree of commit `ref` under `CACHE` (made once with ``git archive``; kept for later runs, so
    that its compiled kernels are cached too)."""
    sha = resolve(ref)
    tree = CACHE / sha[:12]
    if (tree / "tltl_bench" / "__init__.py").is_file():
        return tree
    CACHE.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=CACHE) as tmp:
        archive = Path(tmp) / "tree.tar"
        subprocess.run(["git", "archive", "--format=tar", "-o", str(archive), sha], cwd=ROOT, check=True)
        staged = Path(tmp) / "tree"
        with tarfile.open(archive) as tar:
            tar.extractall(staged, filter="data")
        staged.rename(tree)
    return tree


def probe(tree: Path, *args: str) -> dict:
    """`release_probe.py` in `tree`, in a process of its own; its JSON output."""
    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, str(PROBE), str(tree), *args], cwd=tree, env=env,
                         capture_output=True, text=True)  # fmt: skip
    if out.returncode != 0:
        raise RuntimeError(f"the probe failed in {tree}:\n{out.stderr[-4000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def differences(ours: dict, theirs: dict) -> dict[str, str]:
    """Per probe whose digests differ, where they first do (a step, an episode, a problem)."""
    out = {}
    for name in sorted(set(ours) | set(theirs)):
        a, b = ours.get(name), theirs.get(name)
        if a is None or b is None:
            out[name] = "missing in " + ("this checkout" if a is None else "the reference")
            continue
        if a["all"] == b["all"]:
            continue
        if "steps" in a:
            first = next(
                (i for i, (x, y) in enumerate(zip(a["steps"], b["steps"], strict=False)) if x != y), None
            )
            out[name] = f"step {first} differs" if first is not None else "the number of steps differs"
        else:
            parts = [k for k in a if k not in ("all", "seconds") and a.get(k) != b.get(k)]
            out[name] = "differs in " + ", ".join(parts)
    return out


def compare(ref: str = REFERENCE, size: str = "small", only: list[str] | None = None) -> dict:
    """Probe this checkout and `ref`; ``{"reference", "identical", "differences", "probes"}``."""
    tree = extract(ref)
    args = ["--size", size, *(f"--only={name}" for name in only or [])]
    theirs = probe(tree, *args)["probes"]
    ours = probe(ROOT, *args)["probes"]
    diff = differences(ours, theirs)
    return {"reference": resolve(ref), "size": size, "identical": not diff, "differences": diff,
            "probes": {k: {"digest": v["all"], "seconds": v["seconds"]} for k, v in ours.items()}}  # fmt: skip


def speed(ref: str, repeats: int) -> dict:
    """Paired ratios (this checkout over `ref`) of seconds per step, ABAB… in alternation."""
    tree = extract(ref)
    figures = {}
    for name, steps in (("path", 20), ("robosuite", 30)):
        ratios, ours_s, theirs_s = [], [], []
        for k in range(repeats):
            order = (tree, ROOT) if k % 2 == 0 else (ROOT, tree)
            t = {
                str(p): probe(p, "--time", name, "--time-steps", str(steps))["seconds_per_step"]
                for p in order
            }
            theirs_s.append(t[str(tree)])
            ours_s.append(t[str(ROOT)])
            ratios.append(t[str(ROOT)] / t[str(tree)])
        figures[f"{name} step time, this / reference"] = perf.figure(ratios, "ratio")
        figures[f"{name} step, reference"] = perf.figure([1e3 * s for s in theirs_s], "ms")
        figures[f"{name} step, this checkout"] = perf.figure([1e3 * s for s in ours_s], "ms")
    return figures


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--against", default=REFERENCE, metavar="REF")
    p.add_argument("--size", choices=("small", "full"), default="full")
    p.add_argument("--no-speed", action="store_true")
    p.add_argument("--repeats", type=int, default=6, help="timing repeats per tree (alternated)")
    args = p.parse_args(argv)
    result = compare(args.against, args.size)
    print(f"against {result['reference'][:10]} ({args.size} probes):")
    print("| probe | digest | identical |\n|---|---|---|")
    for name, v in result["probes"].items():
        print(f"| {name} | {v['digest']} | {'no: ' + result['differences'][name] if name in result['differences'] else 'yes'} |")  # fmt: skip
    figures = {"identical probes": perf.figure([float(result["identical"])], "bool")}
    status = 0 if result["identical"] else 1
    if not args.no_speed:
        figures.update(speed(args.against, args.repeats))
        print("\n| step | reference | this checkout | ratio (median of pairs) |\n|---|---:|---:|---:|")
        for name in ("path", "robosuite"):
            r = figures[f"{name} step time, this / reference"]["median"]
            print(f"| {name} | {figures[f'{name} step, reference']['median']:.2f} ms | "
                  f"{figures[f'{name} step, this checkout']['median']:.2f} ms | {r:.3f} |")  # fmt: skip
            if r > 1 + SPEED_TOLERANCE:
                status = 1
    notes = json.dumps({k: v for k, v in result.items() if k != "probes"} | {"digests": result["probes"]})
    if args.against == REFERENCE and args.size == "full" and not args.no_speed:  # the whole comparison only
        perf.write("compare_release", figures, threads=1, notes=notes)
    return status


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
