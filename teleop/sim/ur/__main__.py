"""``python -m teleop.sim.ur --host 127.0.0.1`` runs one controller simulator."""

from teleop.sim.ur.cli import main

raise SystemExit(main())
