"""The mock swarm: N robot processes on one machine, and the emulated hardware they drive."""
