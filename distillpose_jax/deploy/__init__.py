"""Deployment: the model's encoder as ONNX (``export``, int8 by ``quantize_encoder``), its ONNX Runtime sessions
(``onnx``, which ``inference.model`` uses for ``embed_onnx``), and ``onnx_localize.py``, a script that localizes with
numpy and ONNX Runtime alone (and the JAX-free ``pnp`` path where the package is installed).

Layers: ``deploy`` imports neither ``inference`` nor anything above it; ``export`` takes a loaded model as an argument.
"""
