"""laenet: UAV-enabled LAENets with onboard VLM inference (system model, ARPO, LLaRA)."""

__version__ = "0.1.0"
