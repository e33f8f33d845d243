"""How many examples a hypothesis property test draws: its own count, or the nightly profile's."""

from __future__ import annotations

from hypothesis import settings

PROFILE_ENV = "LAENET_HYPOTHESIS_PROFILE"
NIGHTLY_EXAMPLES = 2000


def examples(default: int) -> int:
    """``default`` examples, or :data:`NIGHTLY_EXAMPLES` when the ``nightly`` profile is loaded."""
    return NIGHTLY_EXAMPLES if settings.get_current_profile_name() == "nightly" else default
