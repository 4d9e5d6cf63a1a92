"""Reproduce the paper's Section 4 and test its adaptive-rate claim: ``fingerik reproduce`` and ``fingerik study``."""
