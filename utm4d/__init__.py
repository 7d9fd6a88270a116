"""utm4d: U-space tactical conflict management with 4D trajectories."""

__version__ = "0.1.0"
