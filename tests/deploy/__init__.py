"""Deployment tests: systemd units, the install script, TLS and access control."""
