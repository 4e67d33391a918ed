"""The theory's numpy core that a robot needs at start-up (robot side, numpy only).

- :mod:`~marabunta.model.ring_response`: the ring's collective frequency response H²(ω)
  in closed form.
- :mod:`~marabunta.model.phase_lock`: the steady phase lags of heading consensus under a
  rotating leader, and the information age of a control period.
- :mod:`~marabunta.model.predict`: the ring's predicted H²/N for every degree, from the
  leader's frequency in Hz.

``network: {k: auto}`` (:mod:`marabunta.behaviour.autok`) chooses its ring degree from
these; the lab's theory and analysis use the same functions, so there is one
implementation.  Nothing here imports scipy, matplotlib or networkx.
"""
