"""The system model (paper §III): scenarios, the VLM's tables, the air-to-ground channel and its fading, the
uplink and total latency, the random streams and seed ranges every draw is keyed by, and the reward API with
its built-ins and the typed reward language (§V-C).  It imports nothing of laenet's other layers."""
