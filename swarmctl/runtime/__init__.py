"""Running the agents: parameters from a mission, the in-process message bus, the headless loop,
metrics and the run directory."""
