"""Runtime: the fixed-rate robot loop, clocks, JSON-Lines logs and the mock swarm launcher."""
