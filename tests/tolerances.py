"""Tolerances for tests that compare two *different* computation paths of the same function.

Exactness is kept only where one computation path runs twice (same code, same seed, same batch
shapes): that is determinism, and a difference is a bug. Where two paths compute the same function
(a per-agent ``Linear`` against a grouped ``baddbmm``, a batch of one cell against a batch of
several, a contiguous against a strided input), the results agree only up to float32 rounding,
and which rounding a BLAS kernel makes depends on the CPU (a fresh clone on an AMD EPYC differed
from the machine the tests were written on by one ulp in 109 of 384 actor outputs).

- ``F32_LAYER``: a float32 MLP output computed by two kernels. A dot product of length ``n``
  reordered differs by at most about ``n * u * sum|w_i x_i|`` (``u = 2^-24``); for the actor
  widths here that is a few ulps at unit scale, so ``atol = 1e-6`` (about 8 ulps of 1.0) and
  ``rtol = 1e-5`` leave room for the sums of three layers without hiding a wrong weight
  (which moves outputs by ``1e-3`` or more).
- ``EPISODE_RETURN``: the return of a short episode whose every step goes through float32 actors
  computed in different batches: one-ulp action differences feed the simulator and grow along
  the trajectory, so returns are compared relatively, to ``1e-3``, over episodes of at most 150
  steps (a wrong seed or a wrong attack moves a return by far more: see the seed tests).
"""

from __future__ import annotations

F32_LAYER = {"rtol": 1e-5, "atol": 1e-6}
EPISODE_RETURN = {"rtol": 1e-3, "atol": 1e-3}
