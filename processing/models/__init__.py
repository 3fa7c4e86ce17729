"""The shipped stock-segmentation model (package data: stock_seg.onnx)."""
