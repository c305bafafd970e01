"""Fine-tune a kitchen checkpoint under the present kitchen, then score one robot from the task's start.

The README's measurement of the kitchen's departures for the physics kitchen ("Departures from the
paper"): a `ppo-fspa-cbf-kb` checkpoint trained with an earlier kitchen configuration is trained
`--frames` more under this release's training options (the checkpoint's key is rewritten to them, so the
trainer resumes its weights, optimiser and curriculum), then its policy runs `--trials` trials of one
robot, the scripted expert playing the other, in the chosen backend. `--eval-tighten` sets the margin
the evaluated agents' automata read (the benchmark's kitchen uses ``tighten`` of ``tasks/benchmark.toml``; 0 is the task's own
automaton); trials are scored on the task's predicates either way. `--orientation free` evaluates with
the angular-velocity action passed to the robots (the benchmark's kitchen holds the grippers' orientation);
`--frames 0` evaluates the checkpoint's weights as they are. Prints one table row.

    python benchmarks/transfer_finetune.py results/next/cook_serve/ppo-fspa-cbf-kb/seed0/checkpoint.pt \\
        --out /tmp/finetuned.pt --frames 2097152 --backend robosuite --agent jaco --trials 12
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from tltl_bench.algos.config import load_method
from tltl_bench.bench.evaluate import evaluate
from tltl_bench.bench.tasks import get_task


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--out", required=True, help="where the fine-tuned checkpoint goes (resumed if there)")
    ap.add_argument("--frames", type=int, default=2_097_152, help="frames to train beyond the checkpoint's")
    ap.add_argument("--backend", choices=("path", "robosuite"), default="robosuite")
    ap.add_argument("--agent", choices=("jaco", "baxter"), default="jaco")
    ap.add_argument("--trials", type=int, default=12)
    ap.add_argument("--seed", type=int, default=10_000, help="the first trial's seed")
    ap.add_argument("--eval-tighten", type=float, default=get_task("cook_serve").evals[0].options["tighten"])
    ap.add_argument("--orientation", choices=("hold", "free"), default="hold", help="in the evaluation")
    args = ap.parse_args(argv)
    torch.set_num_threads(2)
    task, method = get_task("cook_serve"), load_method("ppo-fspa-cbf-kb")
    options = {**task.options, **method.env_options()}
    saved = torch.load(args.checkpoint, weights_only=False)
    if not Path(args.out).exists():  # else resume the fine-tuning there
        saved["key"]["env_options"] = dict(options)
        saved["wall_time"] = 0.0
        torch.save(saved, args.out)
    trainer = method.trainer("cook_serve", frames=int(saved["frames"]) + args.frames)
    result = trainer.train(task.env_id, options, int(saved["key"]["seed"]), checkpoint_path=args.out)
    ev_options = {
        **task.options,
        "backend": args.backend,
        "tighten": args.eval_tighten,
        **method.env_options(),
        "hold_orientation": args.orientation == "hold",
    }
    ev_options.pop("horizon")
    res = evaluate(result.act, task.env_id, ev_options, trials=args.trials, steps=task.steps, seed=args.seed,
                   batch=1 if args.backend == "robosuite" else None, _alone=args.agent)[args.agent]  # fmt: skip
    print("| checkpoint | frames | backend | agent | eval tighten | orientation | successes | violations |")
    print("|---|---:|---|---|---:|---|---:|---:|")
    print(f"| {args.checkpoint} | {result.frames:,} | {args.backend} | {args.agent} | {args.eval_tighten} | "
          f"{args.orientation} | "
          f"{res.successes}/{res.trials} | {res.violations} |")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
