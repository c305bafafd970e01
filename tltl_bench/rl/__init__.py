"""The FSPA-augmented MDP (reward, transitions, explanations) and the CBF shield, batched in torch.

This layer sees predicate values and their gradients only: it never imports a simulator.
"""

from tltl_bench.rl.product import CompiledFSPA, RewardInfo
from tltl_bench.rl.shield import CBFShield, ShieldConfig, ShieldResult
from tltl_bench.util.autograd import linearize_by_autograd

__all__ = ["CBFShield", "CompiledFSPA", "RewardInfo", "ShieldConfig", "ShieldResult", "linearize_by_autograd"]
