"""An emulator of the stage's I/O device, built on the core's kernels."""
