"""Wiring: the CLI, the serial driver, the topology and the launcher of the roles."""
