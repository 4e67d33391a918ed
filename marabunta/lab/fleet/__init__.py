"""The fleet: deploy, start, stop and collect a real swarm over ssh (lab side)."""
