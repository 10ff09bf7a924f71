"""Geometric tensor ops for the network: each op in its own file, each with a naive reference twin."""
