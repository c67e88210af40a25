"""Map changes: synthetic and real (TbV) changes, GeoJSON edits and proposals, and the stale/current pairs."""
