"""Deployment files (Zenoh configs, systemd units), shipped as package data: read them with importlib.resources."""
