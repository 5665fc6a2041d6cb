"""Furniture: items in the IKEA-Manual layout (`item`), the procedural generator (`generator`), the IKEA-style
line-drawing renderer (`render`) and the per-step pose dataset (`dataset`, `dataset_cli` = `m2s-dataset`).
ROS-free. See docs/dataset.md."""
