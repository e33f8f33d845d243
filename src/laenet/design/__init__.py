"""LLM-augmented reward design (LLaRA, paper §V-B): prompts, LLM client and the candidate checker.

* :mod:`laenet.design.prompting`: the prompt templates and the initial / refinement chat messages.
* :mod:`laenet.design.llm`: an OpenAI-compatible client with K samples per call, retries, budget and cache.
* :mod:`laenet.design.sandbox`: code extraction, static checks and a run in a separate, limited process.
* :mod:`laenet.design.samples`: synthetic reward contexts for that run.
"""
