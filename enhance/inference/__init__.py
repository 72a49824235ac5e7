"""Inference on real frames, beside training (``enhance.engine``); nothing here trains.

- :mod:`~enhance.inference.frame`: a whole frame or overlapping tiles through a runner (torch,
  onnxruntime, OpenVINO), padded as the registered models' ``ModelInfo`` says;
- :mod:`~enhance.inference.stream` and :mod:`~enhance.inference.rowgemm`: row-streamed inference
  (line buffers per layer; dense 1x1 convolutions as matrix products into them);
- :mod:`~enhance.inference.fuse`: the inference form (BatchNorm folded, activations fused);
- :mod:`~enhance.inference.plan`: will a frame fit in memory, and which tile size does;
- :mod:`~enhance.inference.export`: ONNX, OpenVINO IR and TorchScript, checked against PyTorch;
- :mod:`~enhance.inference.apply`: ``enhance apply`` over folders, images and videos.
"""
