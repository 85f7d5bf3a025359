"""IVF-AStereo explorer: asymmetric stereo matching library (models, data, training, evaluation)."""

__version__ = "0.1.0"
