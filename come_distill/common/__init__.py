"""Neutral helpers every stage may import and that import no stage: errors, shipped configs, layers."""
