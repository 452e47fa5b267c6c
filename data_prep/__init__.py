"""Offline data preparation: raw datasets -> fitted control-point scene records -> array shards."""
