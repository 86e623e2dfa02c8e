"""The master site: the core (modes, indexing, coupling port), device interface and simulated devices, mapping, the site adapter."""
