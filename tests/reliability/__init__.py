"""Reliability tests: bad input over real Zenoh, link cuts between hosts, soak."""
