"""Learning algorithms over the environments: PPO (from TorchRL pieces) and the method configurations.

`train_ppo(env_id, env_options, PPOConfig(...), seed)` trains one policy per agent; `load_method(name)`
reads a method file of `baselines/` (`list_methods()` names them) into a validated `MethodConfig`.
"""

from tltl_bench.algos.config import MethodConfig, list_methods, load_method
from tltl_bench.algos.ppo import PPOConfig, TrainResult, train_ppo

__all__ = ["MethodConfig", "PPOConfig", "TrainResult", "list_methods", "load_method", "train_ppo"]
