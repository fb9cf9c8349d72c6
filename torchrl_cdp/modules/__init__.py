from .actor import ContractiveDiffusionActor
from .ema import EMA

__all__ = ["ContractiveDiffusionActor", "EMA"]
