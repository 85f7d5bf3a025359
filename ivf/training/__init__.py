"""Training (`ivf train`): config, the resumable loop with DDP, and the training state on disk."""
from ivf.training.components import Components
from ivf.training.config import TrainConfig
from ivf.training.trainer import NonFiniteLossError, Trainer, TrainResult, train

__all__ = ["Components", "NonFiniteLossError", "TrainConfig", "TrainResult", "Trainer", "train"]
