"""Training: pure steps (``steps``), the driver with checkpoints and resume (``loop``)."""
