"""Running policies over contexts: zero-shot returns, context-grid evaluations, loaded runs and rollouts."""
