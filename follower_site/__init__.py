"""The follower site: the core (command gate, modes, HOLD, haptic port), handler and feeder drives,
the grip-insert-release sequencer, simulated board and devices, the catheter model, the site adapter."""
