"""whyfail: causal explanations of robot task failures."""

__version__ = "0.1.0"
