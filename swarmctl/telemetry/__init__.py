"""Telemetry: MQTT bridge (``mqtt``), flight recorder (``recorder``), terminal view
(``view``) and flight summary (``summary``). Submodules are imported on use so a
flight without MQTT does not import aiomqtt."""
