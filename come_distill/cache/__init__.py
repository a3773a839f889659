"""The cache builder: a frozen teacher over image segments, once, into `come-cache/1` shards."""
