"""The operator and analysis tools: launch a fleet, record and replay it, export it to
Foxglove and view it live, command it, make its certificates, benchmark it and fly it
through faults."""
