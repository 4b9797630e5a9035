"""``python -m sitl_sim``: the same as the ``sitl-sim`` command."""

from sitl_sim.cli import main

raise SystemExit(main())
