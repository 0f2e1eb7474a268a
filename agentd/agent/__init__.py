"""What an agent is, whatever runs it: its controller built from a mission, the policy
that turns heard neighbour messages into controller inputs, and the referee that judges a
flight. The daemon and the batch simulator both stand on this package, so what is
simulated is what flies."""
