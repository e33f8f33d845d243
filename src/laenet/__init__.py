"""laenet: UAV-enabled LAENets with onboard VLM inference (system model, ARPO, LLaRA).

Importing laenet registers the Gymnasium environment ``laenet/UAVInference-v0`` by its entry-point string,
without importing torch or Gymnasium: at once if Gymnasium is already imported, else as soon as it is.
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import sys
from collections.abc import Sequence
from types import ModuleType

__version__ = "0.1.0"

ENV_ID = "laenet/UAVInference-v0"
ENV_ENTRY_POINT = "laenet.env.gym_env:UAVInferenceEnv"


def register_envs() -> None:
    """Register :data:`ENV_ID` with Gymnasium (idempotent; imports Gymnasium, not the environment)."""
    import gymnasium

    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point=ENV_ENTRY_POINT)


class _RegisterOnImport(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Finds ``gymnasium`` for the normal finders and calls :func:`register_envs` once it has loaded."""

    def find_spec(
        self, name: str, path: Sequence[str] | None, target: ModuleType | None = None
    ) -> importlib.machinery.ModuleSpec | None:
        if name != "gymnasium":
            return None
        sys.meta_path.remove(self)
        spec = next(
            (
                found
                for finder in sys.meta_path
                if hasattr(finder, "find_spec")
                for found in [finder.find_spec(name, path, target)]
                if found is not None
            ),
            None,
        )
        if spec is None or spec.loader is None:
            return spec
        self._loader = spec.loader
        spec.loader = self
        return spec

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType | None:
        return self._loader.create_module(spec)

    def exec_module(self, module: ModuleType) -> None:
        self._loader.exec_module(module)
        register_envs()


if "gymnasium" in sys.modules:
    register_envs()
elif not any(isinstance(finder, _RegisterOnImport) for finder in sys.meta_path):
    sys.meta_path.insert(0, _RegisterOnImport())
