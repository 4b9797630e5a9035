"""The web operator console: a page served from the controller (``swarmctl fly --web``)
and from a recorded flight (``swarmctl replay``). ``protocol`` builds its messages,
``server`` serves them (aiohttp), ``replay`` reads recorded flights. docs/console.md."""
