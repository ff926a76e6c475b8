"""Shared pieces every role imports: environments, networks, configs, data types, the wire."""
