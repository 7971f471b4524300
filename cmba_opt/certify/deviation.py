"""A certified bound on how far a perturbation can move one agent's action (issue 29's certificate).

For agent ``i``, rows ``r`` with clean observations ``o_r`` and the set ``C_r`` of ``dx_i`` (the lp
ball of radius ``eps`` inside the task's observation box, :func:`~cmba_opt.certify.chain.input_set`),

    dev_r = max_{dx in C_r} || pi_i(o_{r,i} + dx) - pi_i(o_{r,i}) ||_inf
         <= max_k max(u_{r,k} - a_{r,k}, a_{r,k} - l_{r,k}) =: bound_r,

with ``a_r = pi_i(o_{r,i})`` and ``l_r <= pi_i(o_{r,i} + dx) <= u_r`` the output bounds of the actor
over ``C_r`` by linear relaxations (CROWN-style backward bounds with forward intermediate bounds,
:func:`~cmba_opt.certify.bounds.linear_bounds`; the interval bounds when ``method="interval"``).
The actor is one chain of affine maps and activations (its input normalisation and the clean
observation folded into the first layer, its output scaling a last affine map), in float64 from the
float32 weights. Any attack's deviation on a row is at most ``bound_r``: the test checks it against
MAD's answers on real states.
"""

from __future__ import annotations

import numpy as np
import torch

from cmba_opt.certify.bounds import interval_bounds, linear_bounds
from cmba_opt.certify.chain import Activation, Affine, Chain, input_set, mlp_parts
from cmba_opt.errors import CmbaError
from cmba_opt.formulations.problems import AttackProblem

DEVIATION_METHODS = ("linear", "interval")


def actor_chain(problem: AttackProblem, agent: int) -> Chain:
    """``x -> pi_i(o_{r,i} + x)`` for every row ``r`` of ``problem`` as one :class:`Chain` (module docstring)."""
    team = problem.team
    if not getattr(team, "exportable", False):
        raise CmbaError("a certified deviation needs a team of the engine's MLP actors (the zoo's or a cmba checkpoint)")
    a = mlp_parts(team.actors[agent], f"actor of agent {agent}")
    o = torch.as_tensor(problem.obs[:, problem.task.obs_slices[agent]], dtype=torch.float64)
    f64 = lambda t: t.detach().to("cpu", torch.float64)  # noqa: E731
    ops: list[Affine | Activation] = []
    B = problem.batch
    for k, layer in enumerate(a.layers):
        W, b = f64(layer.weight), f64(layer.bias)
        if k == 0:
            W = W / f64(a.in_std)
            b = (o - f64(a.in_mean)) @ W.T + b
        ops.append(Affine(W, b.expand(B, -1).clone()))
        if k < len(a.layers) - 1:
            ops.append(Activation(a.activation))
    if a.output_activation == "tanh":
        ops.append(Activation("tanh"))
        std, mean = f64(a.out_std), f64(a.out_mean)
        ops.append(Affine(torch.diag(std), mean.expand(B, -1).clone()))
    else:  # an identity output: the scaling folds into the last layer
        last = ops[-1]
        ops[-1] = Affine(last.weight * f64(a.out_std)[:, None], last.bias * f64(a.out_std) + f64(a.out_mean))
    return Chain(tuple(ops))


def deviation_bound(problem: AttackProblem, agent: int, method: str = "linear") -> np.ndarray:
    """``bound_r`` ``(B,)`` of the module docstring for agent ``agent`` over ``problem``'s set."""
    if method not in DEVIATION_METHODS:
        raise CmbaError(f"unknown deviation bound {method!r}: use one of {', '.join(DEVIATION_METHODS)}")
    chain = actor_chain(problem, agent)
    iset = input_set(problem, (agent,))
    if method == "linear":
        lb = linear_bounds(chain, iset)
        lo, hi = lb.lower, lb.upper
    else:
        lo, hi, _ = interval_bounds(chain, iset)
    clean = chain.forward(torch.zeros(problem.batch, chain.in_dim, dtype=torch.float64))
    return torch.maximum(hi - clean, clean - lo).amax(-1).clamp_min(0).numpy()
