"""The ExelMap network, its losses and training."""
