"""Output drivers: one module per vehicle interface."""
