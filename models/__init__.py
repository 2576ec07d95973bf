"""Torch networks, training and ONNX export (the map-building pipeline lands with the map issue)."""
