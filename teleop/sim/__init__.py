"""Built-in simulators: the tracking service (WebSocket v6) and the UR controllers."""
