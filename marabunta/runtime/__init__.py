"""Runtime: the fixed-rate robot loop, clocks and the robot-side commands (run, check, keygen)."""
