"""stitch console: all I/O, concurrency and wiring around the pure ``core`` package."""
