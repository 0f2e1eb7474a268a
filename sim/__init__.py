"""The simulator: plant models (:mod:`sim.plants`), the protocol emulators and simulated
vehicle processes (:mod:`sim.emulators`), and the batch simulator with its tables and plots
(:mod:`sim.batch`)."""
