"""The reward service: trajectory bank, feedback schedule, queries, labels, reward ensemble."""
