"""Reading laenet's marl-eval files back with marl-eval itself (docs/fleets.md#marl-eval-layout).

``id-marl-eval`` on PyPI pins pandas 1.4.4, which has no wheel for Python 3.11 and no longer builds from source
here, so ``pip install id-marl-eval`` fails; its data tools (``marl_eval.utils``) need only numpy and colorama,
and ``pip install --no-deps id-marl-eval colorama`` installs them.  Without it these checks skip; laenet's own
check of the layout (:func:`laenet.env.marl_eval.check_layout`) runs either way.
"""

from __future__ import annotations

import copy
import math
from typing import Any

import pytest

SKIP_REASON = (
    "marl-eval (id-marl-eval) is not installed: its pins do not install on Python 3.11; "
    "pip install --no-deps id-marl-eval colorama installs its data tools"
)


def marl_eval_tools() -> Any:
    """marl-eval's data processing module, or a skip."""
    return pytest.importorskip("marl_eval.utils.data_processing_utils", reason=SKIP_REASON)


def read_back(data: dict[str, Any], environment: str, metric: str = "negative_latency_s") -> dict[str, Any]:
    """``data`` through marl-eval's own tools, as a user would feed it to them: its data diagnosis (every check
    passes), its processing pipeline (the mean of every logged step equals the mean of the episodes written) and
    its matrices for rliable (runs x tasks per algorithm); returns the processed data."""
    tools = marl_eval_tools()
    from marl_eval.utils.diagnose_data_errors import DiagnoseData

    checks = DiagnoseData(copy.deepcopy(data)).check_data()
    assert checks, "marl-eval found no environment in the file"
    for name, check in checks.items():
        failed = [key for key, value in check.items() if isinstance(value, bool) and not value]
        assert not failed, f"marl-eval's diagnosis of {name}: {failed} fail ({check})"
    processed = tools.data_process_pipeline(copy.deepcopy(data), [metric])
    tasks = data[environment]
    for task, algorithms in tasks.items():
        for algorithm, runs in algorithms.items():
            for run, steps in runs.items():
                written = steps["step_0"][metric]
                got = processed[environment][task][algorithm][run]["step_0"][f"mean_{metric}"]
                assert math.isclose(got, sum(written) / len(written), rel_tol=1e-9, abs_tol=1e-12), (task, algorithm)
    matrices = tools.create_matrices_for_rliable(processed, environment, [metric])
    score = next(key for key in matrices[0] if metric in key)
    runs = len(next(iter(next(iter(tasks.values())).values())))
    for algorithm in next(iter(tasks.values())):
        assert matrices[0][score][algorithm].shape == (runs, len(tasks)), algorithm
    return processed
