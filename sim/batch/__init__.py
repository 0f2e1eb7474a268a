"""The batch simulator: every agent's controller in one process on a shared clock, and
what is built on it (Monte Carlo, table 4.1, the generalization benchmark, the dynamic
table, generated scenarios, the ORCA baseline, result metrics and plots)."""
