"""Training, evaluating and documenting the experts: datasets, training, COCO metrics, live IoU, the model card,
the ONNX export."""
