"""``python -m llama_cpp.server`` of the stand-in: llama-cpp-python's command line (the options laenet uses)."""

import argparse

import uvicorn

from llama_cpp.server.app import create_app
from llama_cpp.server.settings import ModelSettings, ServerSettings

parser = argparse.ArgumentParser()
for name in (
    "--model",
    "--model_alias",
    "--host",
    "--port",
    "--n_ctx",
    "--n_threads",
    "--n_threads_batch",
    "--api_key",
):
    parser.add_argument(name)
args = parser.parse_args()
app = create_app(ServerSettings(api_key=args.api_key), [ModelSettings(args.model, args.model_alias)])
uvicorn.run(app, host=args.host, port=int(args.port))
