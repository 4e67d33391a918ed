"""Control: the heading PID and its Ziegler–Nichols relay auto-tuning (robot side)."""
