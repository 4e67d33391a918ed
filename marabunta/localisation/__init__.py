"""Localisation: the Kalman pose estimate of a real robot (robot side).

- :mod:`~marabunta.localisation.model`: what both engines share: the options, the
  motion model, the command schedule and the start-up gyro bias.
- :mod:`~marabunta.localisation.localiser`: ``Localiser``, the façade, and the factory
  that imports the engine its options name.
- :mod:`~marabunta.localisation.kalman`: the ``filterpy`` engine, the reference.  It is
  the only module that imports filterpy (and so scipy).
- :mod:`~marabunta.localisation.structured`: the ``structured`` engine, the default: the
  same filter in plain floats, with neither.

This package's ``__init__`` imports none of them.
"""
