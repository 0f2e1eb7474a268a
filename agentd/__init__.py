"""Distributed MPC formation control: the agent daemon and its brain."""
