"""v360: build the 360V indoor geometry dataset from scanned 3D buildings."""
__version__ = "0.1.0"
