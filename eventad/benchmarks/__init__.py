"""Library code of the benchmarks (measurements and fixtures) that commands, tests and bench/ share."""
