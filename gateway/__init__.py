"""The WMSN gateway: XBee camera-node traffic in, 3D robot poses and a node map out."""

__version__ = "0.1.0"
