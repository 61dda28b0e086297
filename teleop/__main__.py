"""`python -m teleop` is the same as the `teleop` console script."""

from teleop.cli import main

raise SystemExit(main())
