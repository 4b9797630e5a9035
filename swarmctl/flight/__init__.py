"""Flying a mission: the phases and the flight as a whole (``phases``), and starting the
bundled SITL for a mission (``sitl``)."""

from swarmctl.flight.phases import Flight, FlightReport, PhaseResult, VehicleReport

__all__ = ["Flight", "FlightReport", "PhaseResult", "VehicleReport"]
