"""The study layer: output files, the report, timing and error metrics."""
