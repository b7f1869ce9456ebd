"""Collect: build geo-referenced datasets from street-level panoramas."""
