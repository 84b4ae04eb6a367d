"""Process plumbing of every process (Zenoh, logging, sd_notify, slots); imports only schemas."""
