"""The lab side: everything that never runs on a robot (swarm launcher, fleet, analysis, theory)."""
