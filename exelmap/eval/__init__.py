"""The change-detection evaluation strategies."""
