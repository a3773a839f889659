"""The feature cache: its `come-cache/1` format, the builder and writer, and the readers and stream training uses."""
