"""What the benchmarks share with the tests: a capture rig on the virtual devices, a filled logbook."""
