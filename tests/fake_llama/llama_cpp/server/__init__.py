"""A stand-in for llama-cpp-python's server (tests only; see tests/fake_llama/README.md)."""
