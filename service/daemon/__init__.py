"""The daemon of ``perception serve``: config, worker processes, the service loop, the cluster."""
