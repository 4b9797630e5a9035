"""swarmctl: fly drone swarms with the adaptive-weight Reynolds flocking law over MAVLink."""

__version__ = "0.1.0"
__all__ = ["__version__"]
