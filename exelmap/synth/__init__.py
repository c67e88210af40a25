"""Map changes, GeoJSON edits and the generated demo world."""
