"""``create_app`` of the stand-in server: "loads the model" ($LAENET_FAKE_LOAD_S seconds) and returns the
settings the stub will serve with."""

from __future__ import annotations

import os
import time
from typing import Any

from llama_cpp.server.settings import ModelSettings, ServerSettings


def create_app(
    server_settings: ServerSettings | None = None, model_settings: list[ModelSettings] | None = None
) -> dict[str, Any]:
    time.sleep(float(os.environ.get("LAENET_FAKE_LOAD_S", "0")))
    settings = server_settings or ServerSettings()
    return {"api_key": None if os.environ.get("LAENET_FAKE_IGNORE_KEY") else settings.api_key}
