"""The paper's experiments (§VI-VII), one module each, run by ``laenet reproduce``."""

EXPERIMENTS = ("convergence", "trajectories", "zeta", "multi_round", "power_bandwidth", "resolution", "complexity")
