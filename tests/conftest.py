"""Test-suite settings: hypothesis profiles, and bubblewrap.

- Many tests run candidate code in isolated children, which need bubblewrap: without it the run stops at
  once with the one line that says what to install (``LAENET_TESTS_WITHOUT_BWRAP=1`` runs the rest anyway;
  the isolation tests then skip, or fail under ``$CI``).

- ``ci`` (selected by ``$CI``): the same examples on every run, so CI is reproducible.
- ``nightly`` (selected by ``LAENET_HYPOTHESIS_PROFILE=nightly``): fresh random examples, 2000 per property
  test (see :func:`properties.examples`); run it with
  ``LAENET_HYPOTHESIS_PROFILE=nightly OMP_NUM_THREADS=1 python -m pytest -q -m 'not slow' tests/test_arpo.py
  tests/test_channel_latency.py tests/test_env.py -k 'not cuda'`` (README, "Tests").
"""

import os
import shutil
import sys

import pytest
from hypothesis import settings
from properties import NIGHTLY_EXAMPLES, PROFILE_ENV

from laenet.design.sandbox.bwrap import BWRAP_PACKAGE

WITHOUT_BWRAP_ENV = "LAENET_TESTS_WITHOUT_BWRAP"

settings.register_profile("ci", derandomize=True, print_blob=True)
settings.register_profile("nightly", max_examples=NIGHTLY_EXAMPLES, derandomize=False, print_blob=True, deadline=None)
_profile = os.environ.get(PROFILE_ENV) or ("ci" if os.environ.get("CI") else None)
if _profile:
    settings.load_profile(_profile)


def pytest_sessionstart(session: pytest.Session) -> None:
    if sys.platform == "linux" and shutil.which("bwrap") is None and not os.environ.get(WITHOUT_BWRAP_ENV):
        pytest.exit(
            f"the tests need {BWRAP_PACKAGE}: install it first (Debian/Ubuntu: sudo apt-get install "
            f"{BWRAP_PACKAGE}), or set {WITHOUT_BWRAP_ENV}=1 to skip what needs it",
            returncode=2,
        )
