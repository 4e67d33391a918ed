"""Control: the heading PID and its Ziegler-Nichols relay tuning (pure, injected clock)."""
