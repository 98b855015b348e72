"""Zenoh adapters, one per service (ingest, mapper, comparator, clusterer, worldmodel, viz)."""
