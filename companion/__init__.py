"""AUV NMPC companion: NN-sQP trajectory tracking (Gautam 2024) for an underwater vehicle."""

__version__ = "0.1.0"
