"""Where model-written code runs (docs/trust-boundary.md#trust-boundary): the static rules and the runtime check of a
candidate, bubblewrap and cgroups, the isolated children (their entry point, limits and tasks), the reward in
a process of its own, and the validation of everything a child sends back."""
