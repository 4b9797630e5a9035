"""Flying a mission: the supervisor (``supervisor``), the phases it runs (``phases``), commands
confirmed by telemetry (``confirm``), the report and exit status (``report``), and starting the
bundled SITL for a mission (``sitl``)."""

from swarmctl.flight.report import FlightReport, PhaseResult, VehicleReport
from swarmctl.flight.supervisor import Flight

__all__ = ["Flight", "FlightReport", "PhaseResult", "VehicleReport"]
