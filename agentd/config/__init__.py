"""The configuration files: missions (what the fleet flies), machine files (how one
daemon runs on one machine) and fault injection. Loaded strictly: every error names the
file and the key."""
