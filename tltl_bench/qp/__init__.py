"""Small convex quadratic programs in batches: the solver behind the CBF shield.

``solve_batch`` solves N problems ``min ½ xᵀ diag(P) x + qᵀ x s.t. G x ≤ h, lb ≤ x ≤ ub`` at once (a dual
active-set method compiled with numba, `kernels`, then an interior-point method in batched torch for
what it leaves, `ipm`); ``solve_piqp`` solves one with PIQP, the reference (`reference`). The package
depends on torch, numpy and numba only, and knows nothing of specifications or worlds.
"""

from tltl_bench.qp.batch import QPResult, max_violation, solve_batch
from tltl_bench.qp.reference import solve_piqp

__all__ = ["QPResult", "max_violation", "solve_batch", "solve_piqp"]
