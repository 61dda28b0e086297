"""`python -m teleop` is the same as the `teleop` console script."""

from teleop.cli import console_main

console_main()
