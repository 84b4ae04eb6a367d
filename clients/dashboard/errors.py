"""Domain errors of the dashboard."""

from __future__ import annotations


class DashboardError(Exception):
    """Base of the dashboard's errors."""


class ConfigError(DashboardError, ValueError):
    """A dashboard configuration that cannot be used; the message names the bad value."""
