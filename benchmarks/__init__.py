"""Speed and accuracy benchmarks, run by ``make bench`` (not timed tests)."""
