"""TensorBoard event files through tensorboardX, imported without PyTorch.

tensorboardX imports ``torch`` at its own import whenever PyTorch is installed, only so that it can accept torch
tensors, which this project never logs; that import cost every command that trains or evaluates seconds of its
start (``python -X importtime``; docs/history.md, Part 3). ``summary_writer`` imports tensorboardX with ``torch`` hidden from it, then
unhides it: a later ``import torch`` in the same process works as before. Where torch is imported already, it
is used as it is. No package imports, so training and evaluation both write events through it.
"""

from __future__ import annotations

import sys


def summary_writer(logdir: str):
    """``tensorboardX.SummaryWriter(logdir)``, tensorboardX imported without importing torch."""
    if "torch" in sys.modules or "tensorboardX" in sys.modules:
        from tensorboardX import SummaryWriter
    else:
        sys.modules["torch"] = None  # "import torch" raises ImportError, which tensorboardX takes as "not installed"
        try:
            from tensorboardX import SummaryWriter
        finally:
            del sys.modules["torch"]
    return SummaryWriter(logdir)
