"""LLM-augmented reward design (LLaRA, paper §V-B): prompts, LLM client and the candidate checker.

* :mod:`laenet.design.prompting`: the prompt templates and the initial / refinement chat messages.
* :mod:`laenet.design.llm`: an OpenAI-compatible client with K samples per call, retries, budget and cache.
* :mod:`laenet.design.sandbox`: code extraction, the static allow-list and the runtime check of a candidate.
* :mod:`laenet.design.isolation`: the bubblewrap-isolated children that candidate code only ever runs in,
  and the validation of what they answer; :mod:`laenet.design.child` is their entry point.
* :mod:`laenet.design.samples`: synthetic reward contexts for that run.
"""
