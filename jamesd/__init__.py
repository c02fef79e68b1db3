"""jamesd: the real-time control daemon for the left arm of IIT's humanoid robot James."""

__version__ = "0.1.0"
