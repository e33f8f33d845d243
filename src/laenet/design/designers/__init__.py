"""The designers of the reward-design loop (paper §V-B): the interface every designer implements, the LLM
designer with its client, local server and prompts, and the evolutionary baseline."""
