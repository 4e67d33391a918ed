"""Localisation: the Kalman pose estimate of a real robot (filterpy)."""
