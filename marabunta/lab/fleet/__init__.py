"""The lab side of a real swarm: inventory, deploy, synchronous start/stop, status, collection."""
