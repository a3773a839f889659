"""Sources: image datasets on disk (TartanAir v1/v2, plain folders) as segments, and image decoding."""
