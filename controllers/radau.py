"""Radau IIA collocation on one finite element, as the OCP transcribes with it: the public name.

Defined in `cosim.radau`, on the floor below, because the paper's own plant (`cosim.plants.collocation`)
advances the same element equations the controller predicts with.
"""
from cosim.radau import ROOT_TOL, collocation_matrix, element_residual, radau_step, symbol_type

__all__ = ["ROOT_TOL", "collocation_matrix", "element_residual", "radau_step", "symbol_type"]
