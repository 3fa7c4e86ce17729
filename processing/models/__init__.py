"""The shipped stock-segmentation model (package data: stock_seg.onnx)."""

from pathlib import Path

DEFAULT_MODEL = Path(__file__).resolve().parent / "stock_seg.onnx"
