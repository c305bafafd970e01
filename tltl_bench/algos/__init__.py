"""Learning algorithms over the environments: PPO (from TorchRL pieces), BC and GAIL, the random floor,
and the method configurations.

`train_ppo(env_id, env_options, PPOConfig(...), seed)` trains one policy per agent; `train_bc` and
`train_gail` imitate the scripted experts' demonstrations (`record_demos`); `train_random` is the random
policy every method is compared with (nothing is trained); `load_method(name)` reads a
method file of `baselines/` (`list_methods()` names them) into a validated `MethodConfig`.
"""

from tltl_bench.algos.bc import BCConfig, train_bc
from tltl_bench.algos.config import MethodConfig, list_methods, load_method
from tltl_bench.algos.demos import DemoSet, load_demos, record_demos, save_demos
from tltl_bench.algos.gail import GAILConfig, GAILResult, train_gail
from tltl_bench.algos.ppo import PPOConfig, TrainResult, train_ppo
from tltl_bench.algos.random_policy import RandomConfig, train_random

__all__ = [
    "BCConfig", "DemoSet", "GAILConfig", "GAILResult", "MethodConfig", "PPOConfig", "RandomConfig", "TrainResult",
    "list_methods", "load_demos", "load_method", "record_demos", "save_demos", "train_bc", "train_gail",
    "train_ppo", "train_random",
]  # fmt: skip
