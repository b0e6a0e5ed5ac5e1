"""The companion process: its components (vehicle link, ground link, control loop, supervisor,
persistence, telemetry) and how they are put together (docs/architecture.md)."""
