"""Connection URLs as the link layer sees them: the parser lives in :mod:`swarmctl.urls`.

The mission validator (``swarmctl check``) and the link layer must agree on which URLs
are valid and what they mean, so there is one parser, in the core module
``swarmctl.urls`` that ``swarmctl.mission`` may import without reaching sideways into
``swarmctl.link``. This module names it for the link layer (``Network.open``, the
transports, ``swarmctl.flight``).
"""

from __future__ import annotations

from swarmctl.urls import Endpoint, Scheme, UrlError, parse_url

__all__ = ["Endpoint", "Scheme", "UrlError", "parse_url"]
