"""The attack objective's network as one chain of affine maps and activations, for bound propagation.

For a fixed victim set ``V`` and batch row ``r``, the predicted target coordinates of problem (1)/(2)

    g_r(x) = f_d(s_r, pi(o_r + E_V x))_J,        x = dx_V  (the victims' columns, concatenated)

is one feed-forward network of ``x``: the victims' actors run side by side (block-diagonal
weights), their input normalisation folds into the first layer, the non-victims' actions are
constants (they see clean observations), and the action's output scaling, the dynamics model's input
normalisation and the clean state fold into the first dynamics layer; the model's output
normalisation, the residual ``s + g([s, a])`` and the selection of ``J`` fold into the last layer.
So

    g_r(x) = A_L phi_{L-1}( ... phi_1(A_1 x + b_{1,r}) ... ) + b_{L,r},

with weights ``A_k`` shared by the rows and biases ``b_{k,r}`` per row, computed in float64 from the
float32 weights (exactly representable). :class:`InputSet` holds the rows' sets of ``x``: the box
``max(lo, -eps) <= x <= min(hi, eps)`` of :class:`~cmba_opt.formulations.sets.ConstraintSet` on the
victims' columns, and for p = 1, 2 the lp ball too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from cmba_opt.errors import CmbaError
from cmba_opt.formulations.problems import AttackProblem
from cmba_opt.formulations.sets import Norm
from cmba_opt.nn import MLP

ACTIVATIONS = ("relu", "tanh")


@dataclass(frozen=True)
class Affine:
    """``z = x @ weight.T + bias``: ``weight`` ``(n_out, n_in)`` shared, ``bias`` ``(B, n_out)`` per row."""

    weight: torch.Tensor
    bias: torch.Tensor


@dataclass(frozen=True)
class Activation:
    """An elementwise monotone activation, ``relu`` or ``tanh``."""

    kind: str


@dataclass(frozen=True)
class Chain:
    """``ops`` alternate :class:`Affine` and :class:`Activation`, first and last affine."""

    ops: tuple[Affine | Activation, ...]

    @property
    def in_dim(self) -> int:
        return int(self.ops[0].weight.shape[1])

    @property
    def out_dim(self) -> int:
        return int(self.ops[-1].weight.shape[0])

    @property
    def batch(self) -> int:
        return int(self.ops[0].bias.shape[0])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``g(x)`` for ``x`` ``(B, d)`` in float64 (row r uses row r's biases)."""
        h = x.to(torch.float64)
        for op in self.ops:
            if isinstance(op, Affine):
                h = h @ op.weight.T + op.bias
            else:
                h = torch.relu(h) if op.kind == "relu" else torch.tanh(h)
        return h

    def rows(self, index: torch.Tensor) -> Chain:
        """The chain of batch rows ``index`` (repeats allowed: one row per branch-and-bound leaf)."""
        return Chain(tuple(Affine(op.weight, op.bias[index]) if isinstance(op, Affine) else op for op in self.ops))


@dataclass(frozen=True)
class InputSet:
    """The rows' sets of ``x``: ``lo <= x <= hi`` ``(B, d)`` and ``||x_b||_p <= eps`` for each block
    ``b`` of ``blocks`` (one block for a shared budget; none needed for p = inf, where the box is
    already the intersection)."""

    lo: torch.Tensor
    hi: torch.Tensor
    eps: torch.Tensor
    norm: Norm
    blocks: tuple[tuple[int, int], ...]

    @property
    def batch(self) -> int:
        return int(self.lo.shape[0])

    def rows(self, index: torch.Tensor) -> InputSet:
        return InputSet(self.lo[index], self.hi[index], self.eps[index], self.norm, self.blocks)

    def with_box(self, lo: torch.Tensor, hi: torch.Tensor) -> InputSet:
        return InputSet(lo, hi, self.eps, self.norm, self.blocks)

    def min_linear(self, A: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """A lower bound of ``min_x A x + c`` over the set, ``A`` ``(B, n, d)``, ``c`` ``(B, n)``:
        the box's exact minimum, and for p = 1, 2 the larger of it and the ball's ``-eps ||A_b||_q``
        summed over blocks (both contain the set, so both are valid)."""
        lo, hi = self.lo.unsqueeze(1), self.hi.unsqueeze(1)
        box = (torch.clamp(A, min=0) * lo + torch.clamp(A, max=0) * hi).sum(-1)
        if self.norm == "inf":
            return box + c
        q = {1: float("inf"), 2: 2.0}[self.norm]
        ball = -sum(torch.linalg.vector_norm(A[..., a:b], ord=q, dim=-1) for a, b in self.blocks)
        return torch.maximum(box, ball * self.eps[:, None]) + c

    def argmin_linear(self, A: torch.Tensor) -> torch.Tensor:
        """The box vertex minimising ``A x`` (``A`` ``(B, d)``); feasible for p = inf only."""
        return torch.where(A > 0, self.lo, self.hi)

    def centre(self) -> torch.Tensor:
        return 0.5 * (self.lo + self.hi)


def mlp_parts(m: torch.nn.Module, what: str) -> MLP:
    if not isinstance(m, MLP):
        raise CmbaError(f"bounds need the engine's MLPs; the {what} is a {type(m).__name__}")
    if m.activation not in ACTIVATIONS:
        raise CmbaError(f"bounds support relu and tanh layers; the {what} uses {m.activation}")
    if m.output_activation not in ("identity", "tanh"):
        raise CmbaError(f"bounds support identity or tanh outputs; the {what} ends in {m.output_activation}")
    return m


def _f64(t: torch.Tensor) -> torch.Tensor:
    return t.detach().to("cpu", torch.float64)


def _block_diag(mats: list[torch.Tensor]) -> torch.Tensor:
    return torch.block_diag(*mats)


def _merge(ops: list[Affine | Activation]) -> tuple[Affine | Activation, ...]:
    """Fuse adjacent affine maps (an identity-output actor feeds the dynamics' first layer)."""
    out: list[Affine | Activation] = []
    for op in ops:
        if isinstance(op, Affine) and out and isinstance(out[-1], Affine):
            prev = out.pop()
            op = Affine(op.weight @ prev.weight, prev.bias @ op.weight.T + op.bias)
        out.append(op)
    return tuple(out)


def composite_chain(problem: AttackProblem, victims: tuple[int, ...]) -> tuple[Chain, InputSet]:
    """The chain ``x -> g(x)`` of every row of ``problem`` with victim set ``victims``, and the rows'
    input sets (see the module docstring)."""
    task = problem.task
    if problem.objective.name != "target":
        raise CmbaError(f"bounds certify the target distance of problem (1)/(2), not the {problem.objective.name!r} "
                        "objective (OBJECTIVES in cmba_opt.certify lists what it certifies)")  # fmt: skip
    if problem.objective.horizon != 1:
        raise CmbaError("bounds cover the one-step target (horizon 1); a horizon feeds the model's own predictions "
                        "back through the team, which this propagation does not unroll")  # fmt: skip
    team = problem.team
    if not getattr(team, "exportable", False):
        raise CmbaError("bounds need a team of the engine's MLP actors (load it from the zoo or a cmba checkpoint)")
    actors = [mlp_parts(a, f"actor of agent {i}") for i, a in enumerate(team.actors)]
    dyn = getattr(problem.objective.dynamics, "net", None)
    if dyn is None:
        raise CmbaError("bounds need the engine's DynamicsModel (an MLP f_d)")
    mlp_parts(dyn, "dynamics model")
    V = tuple(int(v) for v in victims)
    vic = [actors[i] for i in V]
    depth = {len(a.layers) for a in vic}
    if len(depth) != 1 or len({a.activation for a in vic}) != 1 or len({a.output_activation for a in vic}) != 1:
        raise CmbaError("the victims' actors differ in depth or activations; bound them one victim at a time")
    B = problem.batch
    o = torch.as_tensor(problem.obs, dtype=torch.float64)
    s = torch.as_tensor(problem.state, dtype=torch.float64)
    oslices, aslices = task.obs_slices, task.act_slices
    ops: list[Affine | Activation] = []
    # the victims' actors, block-diagonal; input normalisation folded into layer 1
    for k in range(len(vic[0].layers)):
        Ws, bs = [], []
        for i, a in zip(V, vic):
            W, b = _f64(a.layers[k].weight), _f64(a.layers[k].bias)
            if k == 0:
                mean, std = _f64(a.in_mean), _f64(a.in_std)
                W = W / std
                b = (o[:, oslices[i]] - mean) @ W.T + b
            else:
                b = b.expand(B, -1)
            Ws.append(W)
            bs.append(b)
        ops.append(Affine(_block_diag(Ws), torch.cat(bs, 1)))
        if k < len(vic[0].layers) - 1:
            ops.append(Activation(vic[0].activation))
    if vic[0].output_activation == "tanh":
        ops.append(Activation("tanh"))
    # actions: the victims' scaled outputs and the others' clean actions; dynamics layer 1
    with torch.no_grad():
        clean = torch.cat([_mlp64(actors[i], o[:, oslices[i]]) for i in range(task.n_agents)], 1)  # (B, A)
    mean, std = _f64(dyn.in_mean), _f64(dyn.in_std)
    S = task.state_dim
    vcols = torch.cat([torch.arange(aslices[i].start, aslices[i].stop) for i in V]) + S
    out_mean = torch.cat([_f64(actors[i].out_mean) for i in V])
    out_std = torch.cat([_f64(actors[i].out_std) for i in V])
    z_fixed = torch.cat([s, clean], 1)
    z_fixed[:, vcols] = out_mean  # the victims' actions are out_mean + out_std * t
    J = torch.as_tensor(problem.objective.target_index[problem.objective.target_weight > 0])
    last = len(dyn.layers) - 1
    for k, layer in enumerate(dyn.layers):
        W, b = _f64(layer.weight), _f64(layer.bias).expand(B, -1)
        if k == 0:  # input normalisation, the clean state and the fixed actions folded in
            W = W / std
            W, b = W[:, vcols] * out_std, (z_fixed - mean) @ W.T + b
        if k == last:  # output normalisation, the residual s + g and the selection of J
            om, osd = _f64(dyn.out_mean)[J], _f64(dyn.out_std)[J]
            resid = s[:, J] if problem.objective.dynamics.predict_delta else torch.zeros(B, len(J), dtype=torch.float64)
            W, b = W[J] * osd[:, None], b[:, J] * osd + om + resid
        else:
            ops.append(Affine(W, b))
            ops.append(Activation(dyn.activation))
            continue
        ops.append(Affine(W, b))
    chain = Chain(_merge(ops))
    return chain, input_set(problem, V)


def _mlp64(m: MLP, x: torch.Tensor) -> torch.Tensor:
    """``m(x)`` in float64 (the same function as :meth:`MLP.forward`)."""
    h = (x - _f64(m.in_mean)) / _f64(m.in_std)
    for k, layer in enumerate(m.layers):
        h = h @ _f64(layer.weight).T + _f64(layer.bias)
        if k < len(m.layers) - 1:
            h = torch.relu(h) if m.activation == "relu" else torch.tanh(h)
    if m.output_activation == "tanh":
        h = torch.tanh(h)
    return h * _f64(m.out_std) + _f64(m.out_mean)


def victim_cols(problem: AttackProblem, victims: tuple[int, ...]) -> np.ndarray:
    """The columns of ``dx`` that ``x = dx_V`` holds, in the order of ``victims``."""
    return np.concatenate([np.arange(*problem.cset.groups[i]) for i in victims])


def input_set(problem: AttackProblem, victims: tuple[int, ...]) -> InputSet:
    """The set of ``x = dx_V`` for every row: the problem's box on the victims' columns, cut to
    ``[-eps, eps]``, and the lp ball (see :class:`InputSet`)."""
    cs = problem.cset
    cols = victim_cols(problem, victims)
    eps = cs.eps.detach().cpu().to(torch.float64)
    lo = torch.maximum(cs.lo.detach().cpu()[:, cols], -eps[:, None])
    hi = torch.minimum(cs.hi.detach().cpu()[:, cols], eps[:, None])
    starts = np.concatenate([[0], np.cumsum([cs.groups[i][1] - cs.groups[i][0] for i in victims])])
    if cs.budget == "shared":
        blocks = ((0, int(starts[-1])),)
    else:
        blocks = tuple((int(a), int(b)) for a, b in zip(starts[:-1], starts[1:]))
    return InputSet(lo.contiguous(), hi.contiguous(), eps, cs.norm, blocks)


def embed(problem: AttackProblem, victims: tuple[int, ...], x: torch.Tensor) -> np.ndarray:
    """``dx`` ``(B, D)`` with ``x`` on the victims' columns and zeros elsewhere."""
    cols = victim_cols(problem, victims)
    dx = np.zeros((x.shape[0], problem.task.obs_dim))
    dx[:, cols] = x.detach().cpu().numpy()
    return dx


def split_at_actions(chain: Chain) -> tuple[Chain, Chain] | None:
    """``(actor, model)`` with ``g = model(tanh(actor(x)))``: ``actor`` maps ``x`` to the victims'
    pre-tanh outputs, ``model`` maps their tanh outputs (the scaled actions, ``a = m + s * t``) to the
    target coordinates; None unless the actors are relu networks ending in tanh (the engine's are)."""
    k = next((i for i, op in enumerate(chain.ops) if isinstance(op, Activation) and op.kind == "tanh"
              and i + 1 < len(chain.ops)), None)  # fmt: skip
    relu_before = all(not (isinstance(op, Activation) and op.kind == "tanh") for op in chain.ops[:k]) if k else False
    if k is None or not relu_before:
        return None
    return Chain(chain.ops[:k]), Chain(chain.ops[k + 1 :])
