"""Data: image sources, the feature cache (format, writer, reader) and the training DataModule."""
