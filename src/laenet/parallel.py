"""What laenet's two job systems share (docs/trust-boundary.md#two-job-systems): the worker count check and the Ray
connection and result loop.

:mod:`laenet.experiments.executor` runs the reproduction's trusted, deterministic, cached runs in a process
pool or on Ray; :mod:`laenet.design.evaluation` runs design-reward's trainings of untrusted candidates, each
in isolated children, on threads or on Ray.  Both connect to Ray with :func:`connect_ray` and collect results
as they finish with :func:`ray_completed`.
"""

from __future__ import annotations

from collections.abc import Generator
from types import ModuleType
from typing import Any

from laenet.errors import LaenetError

RAY_INSTALL_HINT = "pip install 'laenet[ray]'"


def check_workers(workers: int) -> int:
    """``workers`` if it is a usable number of parallel workers (at least 1), else a :class:`LaenetError`."""
    if workers < 1:
        raise LaenetError(f"--workers must be at least 1, got {workers}")
    return workers


def connect_ray(address: str) -> ModuleType:
    """The ``ray`` module, connected to the cluster at ``address`` (``auto``, ``ray://HOST:PORT``, or
    ``local`` to start one here) unless this process already is; a one-line :class:`LaenetError` when Ray
    is not installed or the address is unusable."""
    try:
        import ray
    except ImportError:
        raise LaenetError(f"--ray-address {address}: Ray is not installed ({RAY_INSTALL_HINT})") from None
    if not ray.is_initialized():
        try:
            ray.init(address=address, log_to_driver=False, include_dashboard=False)
        except Exception as exc:  # Ray raises many kinds of errors for an unusable address
            raise LaenetError(f"cannot connect to Ray at '{address}': {type(exc).__name__}: {exc}") from None
    return ray


def ray_completed(ray: ModuleType, refs: list[Any], force: bool = False) -> Generator[Any, None, None]:
    """The object refs ``refs`` one at a time as their tasks finish; if the caller stops early (an exception,
    an interrupt), the tasks still running are cancelled (``force``: their worker processes killed)."""
    waiting = list(refs)
    try:
        while waiting:
            done, waiting = ray.wait(waiting, num_returns=1)
            yield done[0]
    finally:
        for ref in waiting:
            ray.cancel(ref, force=force)
