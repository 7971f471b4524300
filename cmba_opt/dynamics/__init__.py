"""Algorithm 2: collect transitions, fit the dynamics model f_d, measure its error."""

from cmba_opt.dynamics.model import DynamicsModel, load_dynamics

__all__ = ["DynamicsModel", "load_dynamics"]
