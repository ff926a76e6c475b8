"""What a run leaves for others: exported models (`export`), replays and videos (`play`), label
files (`labels export` / `import`, `reward fit`), the Minari dataset, the reward probe."""
