"""The shared domain every package imports: joints and units, limits, errors, message schemas,
the key space, the fixed-rate loop and the coupling laws. Imports nothing above it."""
