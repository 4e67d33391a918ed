"""The hardware doubles: the eBot's firmware and XBee radio modules, on pseudo-terminals.

- :mod:`~marabunta.emulators.ebot`: the emulated eBot firmware over simulated physics
  (``python -m marabunta.emulators.ebot --pty-link PATH``).
- :mod:`~marabunta.emulators.xbee`: emulated XBee modules speaking the API frame protocol
  to the unmodified digi-xbee code.

Robot-side code never imports this package (an import-linter contract in
pyproject.toml): a robot whose body says ``emulate: true`` starts the eBot emulator as a
process, and the mock-swarm launcher and the tests host them.
"""
