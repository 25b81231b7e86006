"""Learning: datasets, labels, networks, training and ONNX export."""
