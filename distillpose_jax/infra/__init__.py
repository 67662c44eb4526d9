"""Infrastructure with no machine learning in it: atomic writes (``atomic``), interrupts (``interrupt``), the
errors a user sees (``errors``), TensorBoard event files (``events``) and the multi-process mesh (``parallel``).

Layers: nothing here imports the rest of the package, so every layer above may use it.
"""
