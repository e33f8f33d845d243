"""The settings of the stand-in server: what llama-cpp-python's take, kept as given."""

from __future__ import annotations

from typing import Any


class ServerSettings:
    def __init__(self, api_key: str | None = None, host: str = "localhost", port: int = 8000, **_: Any) -> None:
        self.api_key, self.host, self.port = api_key, host, port


class ModelSettings:
    def __init__(self, model: str, model_alias: str | None = None, **settings: Any) -> None:
        self.model, self.model_alias, self.settings = model, model_alias, settings
