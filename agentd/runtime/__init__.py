"""What runs on a drone: the agent daemon, its stop signals and the MCAP recorder it can
keep. Never imports the simulator or the tools."""
