"""Session analysis: read a recording, compute the metrics, report them (``teleop analyze``)."""
