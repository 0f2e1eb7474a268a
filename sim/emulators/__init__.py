"""Vehicles on the other end of a real protocol: the PX4 MAVLink and Bebop ARSDK3
emulators, the plant-link vehicle host and the ground truth they publish. Started by
`agentd emulate`."""
