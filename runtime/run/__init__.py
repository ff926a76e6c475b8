"""Running an experiment: the topology, the launcher (a process a role, on Zenoh), serial mode
(every role in one process over the in-memory bus), the recorder and the run's result."""
