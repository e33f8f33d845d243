"""What the two job systems share (:mod:`laenet.parallel`), on a stand-in for Ray's wait and cancel."""

from __future__ import annotations

import sys
from types import ModuleType, SimpleNamespace

import pytest

from laenet.errors import LaenetError
from laenet.parallel import check_workers, connect_ray, ray_completed


class FakeRay(ModuleType):
    """``ray.wait`` that finishes the refs in a fixed order, and ``ray.cancel`` that records its calls."""

    def __init__(self, finish_order: list[str]) -> None:
        super().__init__("ray")
        self.finish_order = list(finish_order)
        self.cancelled: list[tuple[str, bool]] = []

    def wait(self, refs: list[str], num_returns: int) -> tuple[list[str], list[str]]:
        assert num_returns == 1
        first = next(ref for ref in self.finish_order if ref in refs)
        self.finish_order.remove(first)
        return [first], [ref for ref in refs if ref != first]

    def cancel(self, ref: str, force: bool = False) -> None:
        self.cancelled.append((ref, force))


def test_results_come_as_they_finish() -> None:
    ray = FakeRay(["c", "a", "b"])
    assert list(ray_completed(ray, ["a", "b", "c"])) == ["c", "a", "b"]
    assert ray.cancelled == []


@pytest.mark.parametrize("force", [False, True])
def test_stopping_early_cancels_what_still_runs(force: bool) -> None:
    ray = FakeRay(["b", "a", "c", "d"])
    completed = ray_completed(ray, ["a", "b", "c", "d"], force=force)
    assert next(completed) == "b"
    completed.close()  # what an exception or an interrupt in the caller's loop does
    assert ray.cancelled == [("a", force), ("c", force), ("d", force)]


def test_workers_and_ray_errors_are_one_line(monkeypatch: pytest.MonkeyPatch) -> None:
    assert check_workers(3) == 3
    with pytest.raises(LaenetError, match="^--workers must be at least 1, got 0$"):
        check_workers(0)
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    with pytest.raises(LaenetError, match=r"^--ray-address auto: Ray is not installed \(pip install"):
        connect_ray("auto")


def test_an_unusable_address_is_a_user_error(monkeypatch: pytest.MonkeyPatch) -> None:
    def init(**kwargs: object) -> None:
        raise ConnectionError(f"no cluster at {kwargs['address']}")

    fake = SimpleNamespace(is_initialized=lambda: False, init=init)
    monkeypatch.setitem(sys.modules, "ray", fake)
    with pytest.raises(LaenetError, match="^cannot connect to Ray at 'ray://nowhere:1': ConnectionError: no cluster"):
        connect_ray("ray://nowhere:1")
    connected = SimpleNamespace(is_initialized=lambda: True, init=init)  # already connected: not again
    monkeypatch.setitem(sys.modules, "ray", connected)
    assert connect_ray("auto") is connected
