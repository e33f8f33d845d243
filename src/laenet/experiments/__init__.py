"""The paper's experiments (§VI-VII), one module each, run by ``laenet reproduce``, and the ones beyond the
paper (``fleet``)."""

EXPERIMENTS = (
    "convergence",
    "trajectories",
    "zeta",
    "multi_round",
    "power_bandwidth",
    "resolution",
    "complexity",
    "fleet",
)
