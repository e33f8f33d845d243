"""Test-suite settings: hypothesis profiles.

- ``ci`` (selected by ``$CI``): the same examples on every run, so CI is reproducible.
- ``nightly`` (selected by ``LAENET_HYPOTHESIS_PROFILE=nightly``): fresh random examples, 2000 per property
  test (see :func:`properties.examples`); run it with
  ``LAENET_HYPOTHESIS_PROFILE=nightly OMP_NUM_THREADS=1 python -m pytest -q -m 'not slow' tests/test_arpo.py
  tests/test_channel_latency.py tests/test_env.py -k 'not cuda'`` (README, "Tests").
"""

import os

from hypothesis import settings
from properties import NIGHTLY_EXAMPLES, PROFILE_ENV

settings.register_profile("ci", derandomize=True, print_blob=True)
settings.register_profile("nightly", max_examples=NIGHTLY_EXAMPLES, derandomize=False, print_blob=True,
                          deadline=None)
_profile = os.environ.get(PROFILE_ENV) or ("ci" if os.environ.get("CI") else None)
if _profile:
    settings.load_profile(_profile)
