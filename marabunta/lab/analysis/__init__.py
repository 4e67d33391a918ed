"""Analysis: the experimental collective response from run logs, and the linear theory."""
