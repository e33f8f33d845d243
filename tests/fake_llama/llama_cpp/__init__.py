"""A stand-in for llama-cpp-python (tests only; see tests/fake_llama/README.md)."""
