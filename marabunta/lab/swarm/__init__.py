"""The mock swarm: N robot processes on one machine (the hardware they drive is emulated by
:mod:`marabunta.emulators`)."""
