"""Plants, emulators and the batch simulator."""
