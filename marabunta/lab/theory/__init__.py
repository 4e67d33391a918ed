"""Linear theory of leader-follower consensus: the collective frequency response.

Public API (see ``docs/theory.md``)::

    from marabunta.lab.theory import ring, h2, h2_ring, h2_ring_sweep, k_star

Conventions: N counts the followers, the network has N + 1 agents, the leader is
agent 0 (or ``leader=``), ``W = ω0 (D⁻¹A − I)``, ``H(ω) = (iω − W_F)⁻¹ W_L``,
``H² = Σ|h_i|²``; ω and ω0 in the same units (ω0 = 1 by default).
"""

from __future__ import annotations

from marabunta.lab.theory.graphs import (
    MODELS,
    all_to_all,
    as_adjacency,
    caveman,
    from_networkx,
    mesh,
    mesh_eigenvalues,
    mesh_side,
    model_adjacency,
    model_ks,
    random_regular,
    ring,
    ring_eigenvalues,
    validate_model_k,
)
from marabunta.lab.theory.optimal import (
    PaperFrequencies,
    PowerLawFit,
    crossover,
    finite_size_jump,
    fit_power_law,
    floor_frequency,
    k_star,
    paper_frequencies,
)
from marabunta.lab.theory.response import (
    DEFAULT_SAMPLES,
    METHODS,
    consensus_matrix,
    eig_spectrum,
    h2,
    h2_circulant,
    h2_dense,
    h2_eig,
    h2_mesh_sweep,
    h2_model,
    h2_model_sweep,
    h2_ring,
    h2_ring_sweep,
    h2_spectral,
    model_spectrum,
    response_dense,
)

__all__ = [
    "DEFAULT_SAMPLES",
    "METHODS",
    "MODELS",
    "PaperFrequencies",
    "PowerLawFit",
    "all_to_all",
    "as_adjacency",
    "caveman",
    "consensus_matrix",
    "crossover",
    "eig_spectrum",
    "finite_size_jump",
    "fit_power_law",
    "floor_frequency",
    "from_networkx",
    "h2",
    "h2_circulant",
    "h2_dense",
    "h2_eig",
    "h2_mesh_sweep",
    "h2_model",
    "h2_model_sweep",
    "h2_ring",
    "h2_ring_sweep",
    "h2_spectral",
    "k_star",
    "mesh",
    "mesh_eigenvalues",
    "mesh_side",
    "model_adjacency",
    "model_ks",
    "model_spectrum",
    "paper_frequencies",
    "random_regular",
    "response_dense",
    "ring",
    "ring_eigenvalues",
    "validate_model_k",
]
