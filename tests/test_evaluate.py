"""The evaluation protocol run in worker processes gives what it gives in one process."""

from __future__ import annotations

import pytest
import torch

from tltl_bench.bench.evaluate import evaluate


class FixedMap:
    """A deterministic policy that pickles: a fixed random linear map of the observation, squashed."""

    def __init__(self, seed: int = 0):
        self.seed = seed
        self.weights: dict[str, torch.Tensor] = {}

    def __call__(self, agent: str, obs: torch.Tensor) -> torch.Tensor:
        if agent not in self.weights:
            g = torch.Generator().manual_seed(self.seed + len(agent))
            self.weights[agent] = torch.randn(obs.shape[-1], 7, generator=g) * 0.3
        return torch.tanh(obs.float() @ self.weights[agent])


def _dicts(results):
    return {a: r.to_dict() for a, r in results.items()}


def test_workers_give_the_results_of_one_process_with_an_expert_partner():
    options = {"backend": "path", "hold_orientation": True, "goal_features": True}
    kw = dict(trials=3, steps=20, seed=5, batch=1, partner="expert")
    one = evaluate(FixedMap(), "cook_serve-v0", options, **kw)
    two = evaluate(FixedMap(), "cook_serve-v0", options, workers=2, **kw)
    assert _dicts(one) == _dicts(two)
    assert all(r.trials == 3 and len(r.steps) == 3 for r in one.values())


def test_robosuite_trials_in_workers_match_one_process_trial_after_trial():
    # Each worker starts its trials in a fresh robosuite kitchen; in one process trial 2 follows trial 1
    # in the same one. A trial must depend on its seed alone.
    options = {"backend": "robosuite", "hold_orientation": True}
    kw = dict(trials=2, steps=12, seed=3, batch=1)
    one = evaluate(FixedMap(1), "cook_serve-v0", options, **kw)
    two = evaluate(FixedMap(1), "cook_serve-v0", options, workers=2, **kw)
    assert _dicts(one) == _dicts(two)


def test_workers_need_a_policy_that_pickles():
    with pytest.raises(ValueError, match="pickles"):
        evaluate(lambda a, o: torch.zeros(len(o), 7), "cook_serve-v0", {"backend": "path"},
                 trials=2, steps=5, batch=1, workers=2)  # fmt: skip
