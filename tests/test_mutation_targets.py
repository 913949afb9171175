"""Decisions of the nodes, triggers, divergences, wire and transports, asserted directly.

Written against the mutants that `make mutation` found surviving (docs/MUTATION.md):
each test pins what the code decides, not a property that holds by construction.
"""
