from .actor import ContractiveDiffusionActor
from .ema import EMA
from .q_selection import QSelectionActor, QValueMLP, make_qvalue_network

__all__ = ["ContractiveDiffusionActor", "EMA", "QSelectionActor", "QValueMLP", "make_qvalue_network"]
