"""Perception daemon: the pure core (vision2d, vision3d, pipeline) and its Zenoh adapters."""
