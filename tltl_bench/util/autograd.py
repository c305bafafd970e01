"""Predicate values at a predicted state and their action Jacobian by autograd: the shield's linearisation
for any world written in torch that has no faster one of its own (`BatchedWorld.linearize`)."""

from __future__ import annotations

from collections.abc import Callable

import torch


def linearize_by_autograd(
    predicates: Callable[[object], torch.Tensor],
    dynamics: Callable[[object, torch.Tensor], object],
    state: object,
    action: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Predicate values at the predicted next state and their gradients with respect to the action.

    Args:
        predicates: state → (N, P) predicate values (torch, differentiable).
        dynamics: (state, action) → predicted next state (the linear end-effector model of Eq. 15).
        state: the current state (any structure `dynamics` accepts).
        action: (N, A) the RL action.

    Returns:
        (N, P) values at ŝ and (N, P, A) ∂values/∂action. Environments are independent, so one
        backward pass per predicate over the batch sum gives every environment's gradient.
    """
    a = action.detach().clone().requires_grad_(True)
    with torch.enable_grad():
        values = predicates(dynamics(state, a))
        grads = []
        for p in range(values.shape[1]):
            (g,) = torch.autograd.grad(
                values[:, p].sum(), a, retain_graph=p + 1 < values.shape[1], allow_unused=True
            )
            grads.append(torch.zeros_like(a) if g is None else g)
    return values.detach(), torch.stack(grads, dim=1)
