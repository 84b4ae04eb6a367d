"""What measures or demonstrates (benchmarks, demo, simulation); nothing imports it."""
