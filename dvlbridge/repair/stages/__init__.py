"""The repair stages: model-based estimators and the ONNX networks."""
