"""Localisation: the Kalman pose estimate of a real robot (robot side).

:mod:`marabunta.localisation.kalman` imports filterpy (and so scipy); it is imported
only by the bodies that use it, never by this package's ``__init__``.
"""
