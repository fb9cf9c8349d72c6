from .common import ContractionSettings, contraction_term, diffusion_loss
from .dbc import DBCLoss

__all__ = ["ContractionSettings", "DBCLoss", "contraction_term", "diffusion_loss"]
