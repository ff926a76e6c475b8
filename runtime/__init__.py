"""Wiring the roles together: the CLI (cli/), running an experiment (run/: topology, launcher,
serial mode), studies (study/) and what runs leave for others (artefacts/)."""
