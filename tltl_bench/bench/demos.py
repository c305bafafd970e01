"""Expert demonstrations: record them with a scripted expert, save them, read them back.

`record_demos("nav2d-v0", 200)` runs the environment's FSPA-derived scripted expert
(`tltl_bench.envs.nav2d_expert.Nav2dExpert`, `tltl_bench.envs.kitchen.expert.KitchenExpert`) with the
CBF shield on and keeps, per agent, only the episodes whose trajectory robustness against the agent's
task specification is > 0 (the protocol of `tltl_bench.bench.evaluate`), until every agent has
``episodes`` of them or ``max_tries`` episodes were run. `save_demos(demos, DIR)` writes a dataset,
`load_demos(DIR)` reads it back. The command line: ``tltl-bench demos ENV_ID --episodes N --out DIR``.

**Format** (a directory)::

    DIR/meta.json    what was recorded: format version, env id and options, seed, noise, command,
                     per agent episodes kept and tried and the kept episodes' robustness, package
                     versions, and the sha256 of the data (`data_sha256`)
    DIR/data/        a `tensordict` memory-mapped TensorDict (`TensorDict.memmap`): one sub-TensorDict
                     per agent, each a flat batch of T transitions (its kept episodes one after another)

with, per agent (T transitions; D the observation size, A the action size), TorchRL's key convention::

    observation          (T, D) float32  the environment's observation at s_t (world features, then the
                                         one-hot FSPA state q_t), as the core gives it (not clipped)
    action               (T, A) float32  the expert's action (before the shield, which rarely corrects it)
    fspa_state           (T,)   int64    q_t
    episode              (T,)   int64    index of the kept episode (0 .. episodes − 1)
    step                 (T,)   int64    t within the episode
    next/observation     (T, D) float32  the observation at s_{t+1}
    next/fspa_state      (T,)   int64    q_{t+1}
    next/reward          (T,)   float32  the Eq. 11 reward of the step
    next/done            (T,)   bool     the agent's episode ended here (terminated or truncated)
    next/terminated      (T,)   bool     ended at acceptance or in the trap
    next/truncated       (T,)   bool     ended at the horizon
    next/shield_correction (T,) float32  ‖ā‖, the shield's correction of the action

Any tool reads it with ``TensorDict.load_memmap(DIR / "data")`` (or numpy: each leaf is a ``.memmap``
file with its dtype and shape in ``meta.json`` files alongside). `load_demos` also checks the sha256.

The implementation lives in `tltl_bench.algos.demos`: the imitation algorithms record their own
demonstrations, and the algos layer may not import the bench layer (`tests/test_layers.py`); this
module is the public home of the API.
"""

from __future__ import annotations

from tltl_bench.algos.demos import (
    DEMO_FORMAT,
    EXPERTS,
    DemoSet,
    data_sha256,
    load_demos,
    record_demos,
    save_demos,
)

__all__ = ["DEMO_FORMAT", "EXPERTS", "DemoSet", "data_sha256", "load_demos", "record_demos", "save_demos"]
