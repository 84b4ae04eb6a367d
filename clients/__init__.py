"""Subscribers of the perception stream: the shared controller, the dashboard, tools."""
