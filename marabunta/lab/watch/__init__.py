"""``marabunta watch``: a swarm live in a browser, served from the lab machine.

A passive listener on the swarm's comms (:mod:`.listener`) stores what it hears
(:mod:`.state`); an aiohttp server (:mod:`.server`) pushes snapshots to the page
(``static/``, served from this package) over a WebSocket.  Lab side only: a robot
never imports it (the import contracts in pyproject.toml).
"""
