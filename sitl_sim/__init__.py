"""sitl_sim: a fleet of simulated quadcopters in an obstacle field that speaks MAVLink like PX4/ArduPilot."""

__all__: list[str] = []
