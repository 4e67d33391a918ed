"""Localisation: the Kalman pose estimate of a real robot (robot side).

- :mod:`~marabunta.localisation.localiser`: the options, the motion model both engines
  share, the start-up gyro bias, and ``Localiser``, which imports the engine it is given.
- :mod:`~marabunta.localisation.kalman`: the ``filterpy`` engine, the reference.  It is
  the only module that imports filterpy (and so scipy).
- :mod:`~marabunta.localisation.structured`: the ``structured`` engine, the default: the
  same filter in plain floats, with neither.

This package's ``__init__`` imports none of them.
"""
